"""Motion Autoregressive Network (MAN): next-scale prediction of motion tokens (docs/model.md).

A VAR-style GPT-2 transformer over the ``L = sum(t_k)`` token positions of all scales, conditioned
through AdaLN on the SAC condition. Sequence layout in block mode, scales (5, 10, 20), L = 35:

- positions 0..4: the learned start token + a learned start position embedding (the release's
  ``sos_token + pos_start``; the AdaLN condition is the start token plus the pooled SAC features);
- positions 5..14: Linear(code -> width) of the cumulative f_hat of scale 1 resampled to 10, and
  positions 15..34 the same for scales <= 2 resampled to 20 (``quantizer.next_scale_inputs``);
- every position adds its position and level embeddings and its scale's SAC features.

Output position i predicts its own token; the block-causal mask lets a token see its own and all
coarser scales. Token mode (``mask="token"``, one scale: the ``no_tmt`` ablation) is next-token
prediction: position 0 holds the start token, position i > 0 the code vector of token i - 1 (so
``scale_inputs`` are the codes of tokens 0..t_1-2, see ``teacher_inputs``), and output i predicts
token i under a causal mask.

Guidance: ``out = uncond + g * (cond - uncond)`` on logits (or predicted latents), the unconditional
branch being SAC with every feature dropped (the start token stays). ``g`` is the same at every
scale, as the release applies it (measured against its outputs: VAR's ramp ``t = g * k / (K - 1)``
differs by up to 3.5 in the logits); ``g = 1`` is the conditional model alone (no second pass, the
release's setting), ``g = 0`` the unconditional one.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mmar.layout import TRACKER_DIM
from mmar.models import reduced_precision
from mmar.models.control import Control, SACConfig, ScaleAwareControl

MASK_MODES = ("block", "token")
MAX_LOG_TEMPERATURE = math.log(100.0)
START_TOKEN = "sac.start"  # the release's sos_token


@dataclass
class MANConfig:
    """Defaults: the released preset (depth 8, width 512, 8 heads); the paper's appendix size is
    conf/model/motionmar_appendix.yaml."""

    depth: int = 8
    width: int = 512
    heads: int = 8
    codebook_size: int = 1024
    code_dim: int = 64
    scales: tuple[int, ...] = (5, 10, 20)
    tracker_joints: int = 3
    tracker_dim: int = TRACKER_DIM  # values per tracker: 18, or 19 with a device validity mask
    mlp_ratio: float = 4.0
    cond_dropout: float = 0.1
    adaln_gamma: float = 1e-3  # the release's `alng`: gate rows start near zero (AdaLN-zero)
    adaln_scale: float = 0.5  # scale/shift rows
    head_scale: float = 0.02
    drop_path: float | None = None  # None: VAR's 0.1 * depth / 24
    sac: str = "latent"
    mask: str = "block"
    continuous: bool = False  # the continuous_ae ablation: regress C latent values per position

    def __post_init__(self) -> None:
        self.scales = tuple(int(t) for t in self.scales)
        if self.width % self.heads:
            raise ValueError(
                f"MANConfig: width {self.width} is not divisible by heads {self.heads}"
            )
        if self.mask not in MASK_MODES:
            raise ValueError(f"MANConfig: mask must be one of {MASK_MODES}, got {self.mask!r}")
        if self.mask == "token" and len(self.scales) != 1:
            raise ValueError(f"MANConfig: mask='token' needs a single scale, got {self.scales}")
        if self.mask == "block" and len(self.scales) < 2:
            raise ValueError(
                f"MANConfig: scales {self.scales} leave nothing to predict from coarser scales; "
                "a single scale needs mask='token'"
            )

    @property
    def drop_path_rate(self) -> float:
        """The deepest block's drop-path rate (the config keeps None as written: derived values
        are properties, so a config overridden field by field never carries a stale one)."""
        return 0.1 * self.depth / 24 if self.drop_path is None else self.drop_path

    @property
    def length(self) -> int:
        return sum(self.scales)

    @property
    def num_start(self) -> int:
        """Positions filled by the start token: the first scale, or position 0 in token mode."""
        return 1 if self.mask == "token" else self.scales[0]

    @property
    def out_dim(self) -> int:
        return self.code_dim if self.continuous else self.codebook_size


# One generation step: the content of positions ``start..end`` -> their outputs ``[B, n, V]``.
Step = Callable[[Tensor, int, int], Tensor]


class Engine(Protocol):
    """What runs SAC and MAN's blocks during ``rollout`` in place of the exact path
    (``mmar.models.fast``)."""

    sac: nn.Module

    def stepper(self, control: Control) -> Step: ...


@dataclass
class Rollout:
    """``f_hat [B, T, C]`` and the (guided) outputs behind it, ``[B, L, V]`` or ``[B, L, C]``."""

    f_hat: Tensor
    outputs: Tensor


def drop_path(x: Tensor, p: float, training: bool) -> Tensor:
    """Stochastic depth: drop a residual branch per sample, rescaling the kept ones."""
    if p == 0.0 or not training:
        return x
    keep = x.new_empty(x.shape[0], 1, 1).bernoulli_(1.0 - p)
    return x * keep / (1.0 - p)


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1 + scale) + shift


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None) -> Tensor:
    """Softmax attention of the scaled ``q`` over ``k``, ``v`` ``[B, H, n, D]`` under ``mask``.

    A reduced-precision CPU training step attends with two batched products in autocast's dtype
    and a float32 softmax. At MAN's 35 tokens torch's CPU kernels are slow there: the flash
    kernel's bf16 backward took 55 against 15 ms a layer at batch 64, and the math kernel, which
    upcasts q, k and v to float32 and scales both by ``sqrt(scale)``, 75.5 against 61.2 ms a
    layer's attention forward and backward with its linears (docs/speed.md). The scores round to
    bf16 as the kernels' inputs already do (autocast casts q and k first): the outputs agree with
    float64 to 5e-3 either way. Elsewhere (float32 training: bitwise as before, and inference)
    torch's choice of kernel."""
    if reduced_precision.training_dtype(q) is None:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=1.0)
    scores = (q @ k.transpose(-1, -2)).float()
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf"))
    return scores.softmax(dim=-1).to(v.dtype) @ v


class LayerCache:
    """Keys and values ``[B, H, n, D]`` of the positions one attention layer has already seen."""

    def __init__(self) -> None:
        self.keys: Tensor | None = None
        self.values: Tensor | None = None

    def extend(self, keys: Tensor, values: Tensor) -> tuple[Tensor, Tensor]:
        if self.keys is not None:
            keys = torch.cat([self.keys, keys], dim=2)
            values = torch.cat([self.values, values], dim=2)
        self.keys, self.values = keys, values
        return keys, values


class Attention(nn.Module):
    """Cosine attention: L2-normalised Q and K, a learned per-head temperature (init 4, max 100)."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        # VAR's biases: on queries and values only (a key bias only shifts every logit of a query).
        self.qkv = nn.Linear(width, 3 * width, bias=False)
        self.q_bias = nn.Parameter(torch.zeros(width))
        self.v_bias = nn.Parameter(torch.zeros(width))
        self.log_temperature = nn.Parameter(torch.full((1, heads, 1, 1), math.log(4.0)))
        self.proj = nn.Linear(width, width)

    def forward(self, x: Tensor, mask: Tensor | None, cache: LayerCache | None) -> Tensor:
        batch, n, width = x.shape
        bias = torch.cat([self.q_bias, torch.zeros_like(self.q_bias), self.v_bias])
        qkv = F.linear(x, self.qkv.weight, bias).view(batch, n, 3, self.heads, -1)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
        temperature = self.log_temperature.clamp(max=MAX_LOG_TEMPERATURE).exp()
        q, k = reduced_precision.normalize(q) * temperature, reduced_precision.normalize(k)
        if cache is not None:
            k, v = cache.extend(k, v)
        out = attend(q, k, v, mask)
        return self.proj(out.transpose(1, 2).reshape(batch, n, width))


class Block(nn.Module):
    """Pre-norm transformer block with six AdaLN modulation vectors from the condition."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, drop_rate: float) -> None:
        super().__init__()
        hidden = round(width * mlp_ratio)
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(width, heads)
        self.mlp = nn.Sequential(
            nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width)
        )
        # Rows ordered gamma1, gamma2 | scale1, scale2 | shift1, shift2, as VAR's init expects.
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        self.drop_rate = drop_rate

    def forward(
        self, x: Tensor, cond: Tensor, mask: Tensor | None, cache: LayerCache | None
    ) -> Tensor:
        gamma1, gamma2, scale1, scale2, shift1, shift2 = self.ada(cond)[:, None].chunk(6, dim=-1)
        h = self.attn(modulate(self.norm(x), shift1, scale1), mask, cache)
        x = x + drop_path(h * gamma1, self.drop_rate, self.training)
        fc1, gelu, fc2 = self.mlp
        h = fc2(
            reduced_precision.gelu(fc1(modulate(self.norm(x), shift2, scale2)), gelu.approximate)
        )
        return x + drop_path(h * gamma2, self.drop_rate, self.training)


class HeadNorm(nn.Module):
    """AdaLN before the head: scale and shift from the condition."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, shift = self.ada(cond)[:, None].chunk(2, dim=-1)
        return modulate(self.norm(x), shift, scale)


class MotionAutoregressiveNetwork(nn.Module):
    def __init__(self, config: MANConfig) -> None:
        super().__init__()
        self.config = c = config
        self.sac = ScaleAwareControl(
            SACConfig(c.tracker_joints, c.width, c.scales, c.sac, c.cond_dropout, c.tracker_dim)
        )
        self.start_pos = nn.Parameter(torch.zeros(c.num_start, c.width))
        self.input_proj = nn.Linear(c.code_dim, c.width)
        self.pos_embed = nn.Parameter(torch.zeros(c.length, c.width))
        self.level_embed = nn.Embedding(len(c.scales), c.width)
        rates = [c.drop_path_rate * i / max(c.depth - 1, 1) for i in range(c.depth)]  # linear rise
        self.blocks = nn.ModuleList(Block(c.width, c.heads, c.mlp_ratio, p) for p in rates)
        self.head_norm = HeadNorm(c.width)
        self.head = nn.Linear(c.width, c.out_dim)

        levels = torch.tensor([k for k, t in enumerate(c.scales) for _ in range(t)])
        if c.mask == "token":
            mask = torch.ones(c.length, c.length, dtype=torch.bool).tril()
        else:
            mask = levels[None, :] <= levels[:, None]
        self.register_buffer("levels", levels, persistent=False)
        self.register_buffer("mask", mask, persistent=False)
        self._init_weights()

    @torch.no_grad()
    def _init_weights(self) -> None:
        """VAR's initialisation, with the release's AdaLN settings."""
        c = self.config
        std = (1 / (3 * c.width)) ** 0.5
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.Embedding)):
                nn.init.trunc_normal_(module.weight, std=std)
            elif isinstance(module, nn.Conv1d):
                nn.init.trunc_normal_(module.weight, std=0.02)
            else:
                continue
            if getattr(module, "bias", None) is not None:
                nn.init.zeros_(module.bias)
        for embedding in (self.start_pos, self.pos_embed, self.sac.start):
            nn.init.trunc_normal_(embedding, std=std)
        self.head.weight.mul_(c.head_scale)
        self.head_norm.ada[-1].weight.mul_(c.adaln_scale)
        for block in self.blocks:
            block.attn.proj.weight.div_(math.sqrt(2 * c.depth))
            block.mlp[-1].weight.div_(math.sqrt(2 * c.depth))
            block.ada[-1].weight[: 2 * c.width].mul_(c.adaln_gamma)
            block.ada[-1].weight[2 * c.width :].mul_(c.adaln_scale)

    def forward(self, trackers: Tensor, scale_inputs: Tensor) -> Tensor:
        """Teacher forcing: logits ``[B, L, V]`` (continuous: predicted latents ``[B, L, C]``).

        ``trackers [B, T, J, 18]``; ``scale_inputs [B, L - num_start, C]`` from ``teacher_inputs``.
        """
        expected = (
            trackers.shape[0],
            self.config.length - self.config.num_start,
            self.config.code_dim,
        )
        if tuple(scale_inputs.shape) != expected:
            raise ValueError(
                f"MotionAutoregressiveNetwork: scale_inputs must be {list(expected)} "
                f"(mask={self.config.mask!r}), got {list(scale_inputs.shape)}"
            )
        control = self.sac(trackers)
        content = torch.cat([self._start(control), self.input_proj(scale_inputs)], dim=1)
        return self._run(self._embed(content, control, 0), control.cond, self.mask, None)

    def no_weight_decay(self) -> set[str]:
        """Parameters trained without weight decay (as the release): biases and other 1-D ones,
        position/level embeddings and attention temperatures. The start token is decayed: the
        release's is a ``[1, 1, C]`` tensor, outside both its 1-D rule and its exempt names."""
        exempt = ("start_pos", "pos_embed", "level_embed.weight", "log_temperature")
        return {
            n
            for n, p in self.named_parameters()
            if (p.ndim < 2 and n != START_TOKEN) or n.endswith(exempt)
        }

    def teacher_inputs(self, quantizer: nn.Module, indices: list[Tensor]) -> Tensor:
        """``scale_inputs`` for ``forward`` from the ground-truth tokens (or latents) per scale."""
        if self.config.mask == "token":
            return quantizer.codes(indices[0])[:, :-1]
        return quantizer.next_scale_inputs(indices)

    def _start(self, control: Control) -> Tensor:
        # The start token alone, as released: the trackers reach scale 0 through its SAC features
        # and the AdaLN condition, not through its content.
        start = self.sac.start + self.start_pos
        return start.expand(control.cond.shape[0], -1, -1)

    def _embed(self, content: Tensor, control: Control, start: int) -> Tensor:
        """Add position, level and SAC features to the content of positions ``start..start+n``."""
        span = slice(start, start + content.shape[1])
        x = content + self.pos_embed[span] + self.level_embed(self.levels[span])
        return x if control.tokens is None else x + control.tokens[:, span]

    def _run(
        self, x: Tensor, cond: Tensor, mask: Tensor | None, caches: list[LayerCache] | None
    ) -> Tensor:
        for i, block in enumerate(self.blocks):
            x = block(x, cond, mask, None if caches is None else caches[i])
        return self.head(self.head_norm(x, cond))

    def _stepper(self, control: Control, use_cache: bool) -> Step:
        """The exact path's step: the outputs of positions ``start..end`` from their content."""
        if use_cache:
            caches = [LayerCache() for _ in self.blocks]

            def cached(content: Tensor, start: int, end: int) -> Tensor:
                return self._run(self._embed(content, control, start), control.cond, None, caches)

            return cached
        prefix: list[Tensor] = []

        def recomputed(content: Tensor, start: int, end: int) -> Tensor:
            prefix.append(content)
            x = self._embed(torch.cat(prefix, dim=1), control, 0)
            return self._run(x, control.cond, self.mask[:end, :end], None)[:, start:]

        return recomputed

    def _steps(self) -> list[tuple[int, int]]:
        """Position spans generated together: whole scales, or single tokens in token mode."""
        if self.config.mask == "token":
            return [(i, i + 1) for i in range(self.config.length)]
        ends = list(itertools.accumulate(self.config.scales))
        return list(zip([0, *ends[:-1]], ends, strict=True))

    @torch.no_grad()
    def rollout(
        self,
        trackers: Tensor,
        quantizer: nn.Module,
        mode: str = "argmax",
        tau: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        guidance: float = 1.0,
        generator: torch.Generator | None = None,
        use_cache: bool = True,
        engine: Engine | None = None,
    ) -> Rollout:
        """Generate scale by scale (token by token in token mode); call in eval mode.

        With ``use_cache`` each step feeds only its new positions and attends to the cached keys and
        values of earlier ones; without it every step recomputes the whole prefix (for checking).
        ``engine`` runs SAC and the blocks instead of this module's exact path
        (``mmar.models.fast``): decoding, guidance and the quantiser's steps stay the same code.
        """
        c = self.config
        if tuple(quantizer.scales) != c.scales:
            raise ValueError(f"MAN.rollout: quantizer scales {quantizer.scales} != {c.scales}")
        batch = trackers.shape[0]
        guided = guidance != 1.0
        copies = 2 if guided else 1
        drop = torch.arange(copies * batch, device=trackers.device) >= batch
        sac = self.sac if engine is None else engine.sac
        control = sac(trackers.repeat(copies, 1, 1, 1), drop)
        run = self._stepper(control, use_cache) if engine is None else engine.stepper(control)
        content, outputs, token_codes = self._start(control), [], []
        f_hat = None
        sampling = dict(tau=tau, top_k=top_k, top_p=top_p, generator=generator)
        for step, (start, end) in enumerate(self._steps()):
            out = run(content, start, end)
            if guided:
                cond_out, uncond_out = out.chunk(2)
                out = uncond_out + guidance * (cond_out - uncond_out)
            outputs.append(out)
            codes = quantizer.logits_to_codes(out, mode, **sampling)  # continuous: as is
            if c.mask == "token":
                token_codes.append(codes)
            else:
                f_hat = quantizer.add_scale(step, f_hat, codes)
            if end == c.length:
                break
            next_codes = codes if c.mask == "token" else quantizer.next_input(step, f_hat)
            content = self.input_proj(next_codes).repeat(copies, 1, 1)
        if c.mask == "token":
            f_hat = quantizer.add_scale(0, None, torch.cat(token_codes, dim=1))
        return Rollout(f_hat=f_hat, outputs=torch.cat(outputs, dim=1))

    def generate(self, *args, **kwargs) -> Tensor:
        """``f_hat [B, T, C]`` for ``tokenizer.decode``; the arguments of ``rollout``."""
        return self.rollout(*args, **kwargs).f_hat
