"""MAN's fast inference path (issue 18, docs/speed.md): ``rollout``'s math in fewer, larger kernels.

``man.rollout(..., engine=FastMAN(man, precision))`` generates with the same decoding, guidance and
quantiser steps as the exact path; only the blocks run differently. What changes is the order and
grouping of operations, not the math:

- the AdaLN modulation of every block and of the head is one stacked matmul per window (the
  condition is the same for every scale; the exact path recomputes it per block and scale), with
  ``1 + scale`` added once;
- the KV cache is one tensor per window written in place (the exact path concatenates per scale),
  read by two batched products and a softmax (:func:`attend`: the fused attention kernel, which
  the exact path uses, is slower than that at 35 keys on the CPU, but for bf16 at one or two
  windows);
- queries and keys are normalised in one call, in place in the qkv output, with the temperature in
  the same multiply; modulations and residual updates are single ``addcmul`` kernels;
- SAC's two temporal convolutions run as products over neighbouring frames
  (:class:`FastTrackerEncoder`: torch's CPU convolution takes a slow path for one window);
- the linears are :mod:`mmar.models.linears`' (oneDNN on the CPU, bias and GELU fused, weights
  prepacked), and ``precision`` (:data:`PRECISIONS`) picks their arithmetic: float32, bfloat16
  or int8 (dynamic quantisation, fbgemm: weights per output channel, the activations per call).
  Under bf16 the blocks' activations are bf16 as well (:func:`activation_dtype`: the residual
  stream, modulations, attention and KV cache), so no product's output is converted on its way
  to the next; norms and softmax accumulate in float32 inside their kernels, SAC's products run
  in bf16 and return float32, and the logits are float32. Under fp32 and int8 every activation is
  float32, and everything the quantiser does is float32 in every precision. :class:`FastPath`
  also gives the tokenizer's decoder with the fast path's linears (:func:`decoder_precision`):
  float32 under fp32, bf16 under bf16, and under int8 bf16 where the CPU multiplies it natively.

In float32 it equals the exact path to 1e-5 (tests/models/test_fast.py). An engine is a snapshot of
MAN's weights: :class:`FastPath` rebuilds it when they change.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mmar.models.control import Control
from mmar.models.linears import PRECISIONS, make_linear, with_linears
from mmar.models.man import MAX_LOG_TEMPERATURE, Block, MotionAutoregressiveNetwork, Step
from mmar.models.tokenizer import MotionTokenizer

# The tokenizer's decoding parts (its encoder and quantiser stay float32 whatever the precision).
DECODER_PARTS = ("tracker_proj", "decoder", "head")
NORM_EPS = 1e-12  # F.normalize's
MODULATIONS = 6  # per block: gamma1, gamma2, scale1, scale2, shift1, shift2 (the Block's order)
SCALE_ROWS = (2, 3)
FUSED_BF16_BATCH = 2  # the largest batch that attends with the fused kernel in bf16


class FastBlock(nn.Module):
    """One AdaLN block of MAN (:class:`mmar.models.man.Block`) on precomputed modulations."""

    def __init__(self, block: Block, precision: str) -> None:
        super().__init__()
        attn, fc1, fc2 = block.attn, block.mlp[0], block.mlp[2]
        self.heads, self.eps = attn.heads, block.norm.eps
        bias = torch.cat([attn.q_bias, torch.zeros_like(attn.q_bias), attn.v_bias]).detach()
        # keep: in bf16 every product returns bf16, the dtype of the block's activations
        self.qkv = make_linear(attn.qkv.weight, bias, precision, keep=True)
        self.proj = make_linear(attn.proj.weight, attn.proj.bias, precision, keep=True)
        # GELU fused into fc1's product
        self.fc1 = make_linear(fc1.weight, fc1.bias, precision, "gelu_tanh", keep=True)
        self.fc2 = make_linear(fc2.weight, fc2.bias, precision, keep=True)
        temperature = attn.log_temperature.detach().clamp(max=MAX_LOG_TEMPERATURE).exp()
        temperature = temperature.view(self.heads, 1)
        # One multiply scales the normalised queries by the temperature and leaves the keys.
        self.register_buffer("qk_scale", torch.stack([temperature, torch.ones_like(temperature)]))

    def forward(self, x: Tensor, modulation: Tensor, cache: Tensor, start: int, end: int) -> Tensor:
        """``x [B, n, W]`` of positions ``start..end``; ``modulation [B, 6, W]`` (scale rows
        already ``1 + scale``); ``cache [2, B, H, L, D]`` the window's keys and values."""
        batch, n, width = x.shape
        gamma1, gamma2, scale1, scale2, shift1, shift2 = modulation.split(1, dim=1)
        h = torch.addcmul(shift1, F.layer_norm(x, (width,), eps=self.eps), scale1)
        qkv = self.qkv(h).view(batch, n, 3, self.heads, -1)
        qk = qkv[:, :, :2]
        # one factor per head vector, in qk's dtype: a mixed-dtype in-place multiply would copy qk
        qk.mul_((self.qk_scale / qk.norm(dim=-1, keepdim=True).clamp_min(NORM_EPS)).to(qk.dtype))
        cache[:, :, :, start:end] = qkv[:, :, 1:].permute(2, 0, 3, 1, 4)
        keys, values = cache[:, :, :, :end]  # [B, H, end, D] each, batch and heads one stride
        out = attend(qkv[:, :, 0].transpose(1, 2), keys, values)
        x = torch.addcmul(x, self.proj(out.transpose(1, 2).reshape(batch, n, width)), gamma1)
        h = torch.addcmul(shift2, F.layer_norm(x, (width,), eps=self.eps), scale2)
        return torch.addcmul(x, self.fc2(self.fc1(h)), gamma2)


def activation_dtype(precision: str) -> torch.dtype:
    """The blocks' activations (residual stream, modulations, KV cache): bf16 under bf16, where
    every product of a block returns bf16 and none is converted (the conversions had taken some 7 %
    of a batch of 64 windows, docs/speed.md), float32 under fp32 and int8 (fbgemm's products
    return float32)."""
    return torch.bfloat16 if precision == "bf16" else torch.float32


def attend(q: Tensor, keys: Tensor, values: Tensor) -> Tensor:
    """Softmax attention of ``q [B, H, n, D]`` (scaled already) over at most 35 keys.

    Two batched products and a softmax beat the fused kernel's per-head blocks at so few keys,
    except for bf16 at one or two windows, where the fused kernel is 1.2-2x faster than bf16
    products that small (docs/speed.md).
    """
    if q.dtype == torch.bfloat16 and q.shape[0] <= FUSED_BF16_BATCH:
        return F.scaled_dot_product_attention(q, keys, values, scale=1.0)
    return (q @ keys.transpose(-1, -2)).softmax(dim=-1) @ values


def conv_taps(conv: nn.Conv1d) -> Tensor:
    """A ``Conv1d`` of kernel 3 (padding 1) as a Linear's weight over :func:`neighbours`."""
    if conv.kernel_size != (3,) or conv.padding != (1,) or conv.stride != (1,) or conv.groups != 1:
        raise ValueError(f"conv_taps: expected a plain kernel-3 'same' Conv1d, got {conv}")
    return conv.weight.detach().permute(0, 2, 1).flatten(1)  # [out, 3 * in], tap-major


def neighbours(x: Tensor) -> Tensor:
    """``[B, T, C] -> [B, T, 3C]``: frames ``t - 1, t, t + 1`` side by side (zero past the ends)."""
    padded = F.pad(x, (0, 0, 1, 1))
    frames = x.shape[1]
    return torch.cat([padded[:, k : k + frames] for k in range(3)], dim=-1)


class FastTrackerEncoder(nn.Module):
    """SAC's :class:`~mmar.models.control.TrackerEncoder` with its convolutions as products over
    neighbouring frames (torch's CPU convolution takes a slow path for a single window); products
    in bf16 under bf16 (as autocast runs convolutions), float32 otherwise, the output float32."""

    def __init__(self, encoder: nn.Module, precision: str = "fp32") -> None:
        super().__init__()
        conv1, _, conv2 = encoder.temporal
        precision = "bf16" if precision == "bf16" else "fp32"  # int8 is MAN's blocks' only
        self.embed = make_linear(encoder.embed.weight, encoder.embed.bias, precision, keep=True)
        self.conv1 = make_linear(conv_taps(conv1), conv1.bias, precision, "relu", keep=True)
        self.conv2 = make_linear(conv_taps(conv2), conv2.bias, precision)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(neighbours(self.conv1(neighbours(self.embed(x)))))


def fast_sac(sac: nn.Module, precision: str = "fp32") -> nn.Module:
    """MAN's SAC with :class:`FastTrackerEncoder` (a shallow copy: its other parts are SAC's)."""
    fast = copy.copy(sac)
    fast._modules = dict(sac._modules)
    fast._modules["encoder"] = FastTrackerEncoder(sac.encoder, precision)
    return fast


class FastMAN(nn.Module):
    """SAC's encoder, the blocks and the head of a frozen MAN for ``rollout(..., engine=...)``;
    the input projection and the embeddings are MAN's own modules."""

    def __init__(self, man: MotionAutoregressiveNetwork, precision: str = "fp32") -> None:
        super().__init__()
        if precision not in PRECISIONS:
            raise ValueError(f"FastMAN: precision must be one of {PRECISIONS}, got {precision!r}")
        if man.training:
            raise RuntimeError("FastMAN: call man.eval() first (it has no drop-path)")
        c = man.config
        self.man, self.precision = man, precision
        self.activations = activation_dtype(precision)
        self.sac = fast_sac(man.sac, precision)
        adas = [block.ada[-1] for block in man.blocks] + [man.head_norm.ada[-1]]
        weight = torch.cat([ada.weight.detach() for ada in adas])
        self.ada = make_linear(weight, torch.cat([ada.bias.detach() for ada in adas]), precision)
        offset = torch.zeros(MODULATIONS * c.depth + 2, c.width, device=weight.device)
        rows = [MODULATIONS * i + r for i in range(c.depth) for r in SCALE_ROWS]
        offset[[*rows, MODULATIONS * c.depth]] = 1.0  # every scale row, the head's included
        self.register_buffer("offset", offset)
        self.layers = nn.ModuleList(FastBlock(block, precision) for block in man.blocks)
        self.head = make_linear(man.head.weight, man.head.bias, precision)
        self.head_eps = man.head_norm.norm.eps

    def stepper(self, control: Control) -> Step:
        man, c = self.man, self.man.config
        batch = control.cond.shape[0]
        modulations = self.ada(F.silu(control.cond)).view(batch, -1, c.width) + self.offset
        modulations = modulations.to(self.activations)
        head_scale, head_shift = modulations[:, -2:].split(1, dim=1)
        shape = (c.depth, 2, batch, c.heads, c.length, c.width // c.heads)
        cache = control.cond.new_empty(shape, dtype=self.activations)

        def run(content: Tensor, start: int, end: int) -> Tensor:
            x = man._embed(content, control, start).to(self.activations)
            for i, layer in enumerate(self.layers):
                rows = modulations[:, MODULATIONS * i : MODULATIONS * (i + 1)]
                x = layer(x, rows, cache[i], start, end)
            x = torch.addcmul(
                head_shift, F.layer_norm(x, (c.width,), eps=self.head_eps), head_scale
            )
            return self.head(x)

        return run


def reduced_decoder(tokenizer: MotionTokenizer, precision: str) -> MotionTokenizer:
    """The tokenizer whose ``decode`` runs its linears as the fast path's, in ``precision`` (a
    shallow copy: the encoder, quantiser and every parameter are the tokenizer's own)."""
    reduced = copy.copy(tokenizer)
    reduced._modules = dict(tokenizer._modules)
    for part in DECODER_PARTS:
        if getattr(tokenizer, part) is not None:
            reduced._modules[part] = with_linears(getattr(tokenizer, part), precision)
    return reduced


def float32_encoder(tokenizer: MotionTokenizer) -> MotionTokenizer:
    """The tokenizer whose ``encode`` runs its encoder's linears as the fast path's in float32
    (oneDNN, prepacked: 2.1x faster at a batch of 64 windows on the CPU of docs/speed.md); the
    same float32 math, only another kernel's rounding (a shallow copy, as :func:`reduced_decoder`)."""
    fast = copy.copy(tokenizer)
    fast._modules = dict(tokenizer._modules)
    for part in ("encoder", "to_code"):
        fast._modules[part] = with_linears(getattr(tokenizer, part), "fp32")
    return fast


def decoder_precision(precision: str, device: torch.device) -> str:
    """The decoder's linears follow MAN's precision, except that int8 is MAN's only (the decoder's
    output is the motion itself): under int8 the decoder rounds to bf16 where the device
    multiplies bf16 natively, and stays float32 elsewhere."""
    from mmar.models.precision import has_bf16_units

    if precision != "int8":
        return precision
    return "bf16" if has_bf16_units(device) else "fp32"


def weights_key(module: nn.Module) -> tuple:
    """Changes whenever a parameter is replaced, moved or modified in place (optimiser steps,
    ``load_state_dict`` and ``.to()`` all do one of these)."""
    return tuple((p.data_ptr(), p._version, p.dtype) for p in module.parameters())


class FastPath:
    """A MAN's :class:`FastMAN` and the tokenizer's decoder in the matching precision (and its
    float32 encoder, :meth:`encoder`), built on first use and rebuilt when their weights change.

    A plain object, not a module: a predictor holding it keeps its state dict unchanged.
    ``precision`` may be ``"auto"`` (:func:`mmar.models.precision.resolve`, once per MAN build).
    """

    def __init__(self, precision: str = "fp32") -> None:
        from mmar.models.precision import check

        self.precision = check(precision)
        self.resolved: str | None = None  # the concrete precision, once MAN's engine is built
        self._built: dict[str, tuple[tuple, nn.Module, nn.Module]] = {}

    def engine(self, man: MotionAutoregressiveNetwork) -> FastMAN:
        def build(man: MotionAutoregressiveNetwork) -> FastMAN:
            from mmar.models.precision import resolve

            self.resolved = resolve(self.precision, man)
            self._built.pop("decoder", None)  # its precision follows MAN's
            return FastMAN(man, self.resolved)

        return self._cached("engine", man, build)

    def decoder(self, tokenizer: MotionTokenizer) -> MotionTokenizer:
        """Call after :meth:`engine` (it fixes the precision)."""
        precision = decoder_precision(self.resolved or "fp32", next(tokenizer.parameters()).device)
        return self._cached("decoder", tokenizer, lambda t: reduced_decoder(t, precision))

    def encoder(self, tokenizer: MotionTokenizer) -> MotionTokenizer:
        """:func:`float32_encoder` of the tokenizer (in any precision)."""
        return self._cached("encoder", tokenizer, float32_encoder)

    def _cached(self, name: str, source: nn.Module, build) -> nn.Module:
        key = weights_key(source)
        entry = self._built.get(name)
        if entry is None or entry[1] is not source or entry[0] != key:
            entry = self._built[name] = (key, source, build(source))
        return entry[2]
