"""What a reduced-precision (bf16) CPU training step computes differently (docs/speed.md).

Under CPU bf16 autocast some of torch's ops are slow at MotionMAR's sizes or stay in float32:
the attention kernels' bf16 backward at 35 tokens (:func:`mmar.models.man.attend`),
``F.normalize``'s backward (nine elementwise ops; :func:`normalize` takes five), the tanh
GELU (:func:`gelu`) and the GRU (:class:`~mmar.models.refiner.MotionRefiner`). Each of those
takes its lever only inside such a step, :func:`training_dtype`, so float32 training (which
trained every shipped record), validation and inference keep torch's ops, bitwise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

REDUCED = (torch.bfloat16, torch.float16)


def training_dtype(x: Tensor) -> torch.dtype | None:
    """The reduced dtype of a CPU training step ``x`` belongs to (gradients on, under autocast to
    bf16 / float16 or of a network held in it), else None."""
    if x.device.type != "cpu" or not torch.is_grad_enabled():
        return None
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    return dtype if dtype in REDUCED else None


class L2Normalize(torch.autograd.Function):
    """``F.normalize(x, dim=-1, eps)`` computed in float32 (or wider) and returned in ``x``'s
    dtype, with its backward in five ops: ``(g - y (g . y)) / |x|``, the projection left out where
    the norm was clamped to ``eps``."""

    @staticmethod
    def forward(ctx, x: Tensor, eps: float) -> Tensor:
        wide = x.to(torch.promote_types(x.dtype, torch.float32))
        norm = torch.linalg.vector_norm(wide, dim=-1, keepdim=True)
        kept = norm > eps
        norm = norm.clamp_min_(eps)
        y = wide / norm
        ctx.save_for_backward(y, norm, kept)
        return y.to(x.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        y, norm, kept = ctx.saved_tensors
        wide = grad.to(y.dtype)
        projection = (wide * y).sum(-1, keepdim=True).mul_(kept)
        return (wide - y * projection).div_(norm).to(grad.dtype), None


def normalize(x: Tensor, eps: float = 1e-12) -> Tensor:
    """``F.normalize(x, dim=-1)``; in a reduced-precision CPU training step :class:`L2Normalize`."""
    if training_dtype(x) is None:
        return F.normalize(x, dim=-1, eps=eps)
    return L2Normalize.apply(x, eps)


def gelu(x: Tensor, approximate: str = "none") -> Tensor:
    """``F.gelu(x, approximate)``; in a reduced-precision CPU training step always the erf form.

    ATen's CPU kernel of the tanh form took 2.4x the erf form's time forward and backward in bf16
    (11.1 against 4.6 ms at ``[64, 35, 2048]``, MAN's MLP at batch 64). The two differ by at most
    4.7e-4 (at x = 2.7), about the rounding bf16 gives the activations themselves: their bf16
    values differ for 1 % of bf16 inputs in [-8, 8], by one step wherever |GELU| >= 0.1
    (tested). Float32 training, validation and inference keep the tanh form MAN is defined with
    (VAR's).
    """
    if approximate == "tanh" and training_dtype(x) is not None:
        approximate = "none"
    return F.gelu(x, approximate=approximate)
