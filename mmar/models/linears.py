"""The fast path's Linear layers (:mod:`mmar.models.fast`): one product per layer, in a precision.

- float32 / bfloat16 (:class:`FusedLinear`): on the CPU through oneDNN
  (``torch.ops.mkldnn._linear_pointwise``, the kernel ``torch.compile``'s CPU backend emits for a
  Linear), with the bias and a following activation fused into the product; elsewhere ``F.linear``
  and then the activation. oneDNN matters on x86: torch's default float32 GEMM (MKL) takes a slower
  path on AMD CPUs than oneDNN's AVX-512 kernels, the fused bias saves the output copy that
  ``addmm`` makes first, and weights prepacked once into oneDNN's blocked layout (a copy of each
  weight) make the few-row products of batch 1 1.5-3x faster (docs/speed.md). In bf16 the input is
  rounded to bf16 and the output returned in float32, or kept in bf16 (``keep``) when another bf16
  product reads it next, as autocast would.
- int8 (:func:`int8_linear`): fbgemm's dynamically quantised Linear, weights per output channel.

:func:`with_linears` gives a module whose every ``nn.Linear`` computes so (other tensors shared).
"""

from __future__ import annotations

import copy
import math
import warnings
from functools import partial

import torch
import torch.nn.functional as F
from torch import Tensor, nn

PRECISIONS = ("fp32", "bf16", "int8")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
# name -> (oneDNN post-op, its algorithm, the same applied after a plain product)
ACTIVATIONS = {
    "none": ("none", "", None),
    "gelu": ("gelu", "none", F.gelu),
    "gelu_tanh": ("gelu", "tanh", partial(F.gelu, approximate="tanh")),
    "relu": ("relu", "", F.relu),
}
ACTIVATION_OF = {nn.GELU: lambda m: "gelu_tanh" if m.approximate == "tanh" else "gelu",
                 nn.ReLU: lambda m: "relu"}  # fmt: skip


def onednn(device: torch.device) -> bool:
    return device.type == "cpu" and torch.backends.mkldnn.is_available()


class FusedLinear(nn.Module):
    """``activation(x W^T + b)`` in float32 or bfloat16 (see the module doc)."""

    def __init__(
        self,
        weight: Tensor,
        bias: Tensor | None,
        precision: str = "fp32",
        activation: str = "none",
        keep: bool = False,
    ) -> None:
        super().__init__()
        self.dtype, self.keep = DTYPES[precision], keep
        self.post_op, self.algorithm, self.after = ACTIVATIONS[activation]
        self.onednn = onednn(weight.device)
        weight = weight.detach().to(self.dtype)
        if self.onednn:  # oneDNN's blocked layout, once: 1.5-3x faster products at a few rows
            weight = torch.ops.mkldnn._reorder_linear_weight(weight, None)
        self.register_buffer("weight", weight)
        self.register_buffer("bias", None if bias is None else bias.detach().to(self.dtype))

    def forward(self, x: Tensor) -> Tensor:
        x = x.to(self.dtype)
        if self.onednn:
            out = torch.ops.mkldnn._linear_pointwise(
                x, self.weight, self.bias, self.post_op, [], self.algorithm
            )
        else:
            out = F.linear(x, self.weight, self.bias)
            out = out if self.after is None else self.after(out)
        return out if self.keep else out.float()


class Int8Activation(nn.Module):
    """fbgemm's dynamic Linear followed by an activation (it fuses none)."""

    def __init__(self, linear: nn.Module, activation: str) -> None:
        super().__init__()
        self.linear, self.after = linear, ACTIVATIONS[activation][2]

    def forward(self, x: Tensor) -> Tensor:
        out = self.linear(x)
        return out if self.after is None else self.after(out)


def int8_linear(weight: Tensor, bias: Tensor | None, activation: str = "none") -> nn.Module:
    """fbgemm's dynamically quantised Linear, weights symmetric per output channel.

    torch 2.13 marks ``torch.ao.quantization`` deprecated in favour of torchao (not a dependency);
    its kernels are the ones this uses, so the warnings are silenced here only.
    """
    if weight.device.type != "cpu":
        raise ValueError("precision='int8' runs on the CPU only (fbgemm's dynamic Linear)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*quantize_per_tensor.*")
        from torch.ao.nn.quantized.dynamic import Linear as DynamicLinear
        from torch.ao.quantization import per_channel_dynamic_qconfig

        float_linear = nn.Linear(weight.shape[1], weight.shape[0], bias=bias is not None)
        with torch.no_grad():
            float_linear.weight.copy_(weight)
            if bias is not None:
                float_linear.bias.copy_(bias)
        float_linear.qconfig = per_channel_dynamic_qconfig
        linear = DynamicLinear.from_float(float_linear)
    return linear if activation == "none" else Int8Activation(linear, activation)


def make_linear(
    weight: Tensor,
    bias: Tensor | None,
    precision: str,
    activation: str = "none",
    keep: bool = False,
) -> nn.Module:
    """One layer of the fast path; ``keep``: bf16 output for a bf16 product that reads it next."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "int8":
        return int8_linear(weight, bias, activation)
    return FusedLinear(weight, bias, precision, activation, keep and precision == "bf16")


def with_linears(module: nn.Module, precision: str) -> nn.Module:
    """``module`` with every ``nn.Linear`` (itself included) made by :func:`make_linear`, and an
    activation between two Linears of a Sequential fused into the first: a copy sharing every
    other parameter and buffer."""
    if type(module) is nn.Linear:
        return make_linear(module.weight, module.bias, precision)
    shared = {id(t): t for t in [*module.parameters(), *module.buffers()]}
    module = copy.deepcopy(module, memo=shared)
    for parent in list(module.modules()):
        children = list(parent.named_children())
        for i, (name, child) in enumerate(children):
            if type(child) is not nn.Linear:
                continue
            follow = children[i + 1 : i + 3] if isinstance(parent, nn.Sequential) else []
            fused = (
                len(follow) == 2
                and type(follow[0][1]) in ACTIVATION_OF
                and type(follow[1][1]) is nn.Linear
            )
            activation = ACTIVATION_OF[type(follow[0][1])](follow[0][1]) if fused else "none"
            setattr(parent, name, make_linear(child.weight, child.bias, precision, activation,
                                              keep=fused))  # fmt: skip
            if fused:
                setattr(parent, follow[0][0], nn.Identity())
    return module


def linear_flops(x, weight, *args, out_shape=None, **kwargs) -> int:
    """``torch.utils.flop_counter`` formula of oneDNN's Linear (it knows none): 2 per
    multiply-add (the shapes of the input and of the output)."""
    return 2 * math.prod(out_shape) * x[-1]


FLOP_FORMULAS = {torch.ops.mkldnn._linear_pointwise: linear_flops}
