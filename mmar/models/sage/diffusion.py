"""SAGE's stratified latent diffusion: DiT-style AdaLN denoisers, a cosine schedule, DDIM sampling.

The upper-body denoiser generates the upper part's standardised latent (see
:mod:`mmar.models.sage.vqvae`) from the trackers; the lower-body one generates the lower part's
from the trackers and the upper latent.

- **Schedule** (Nichol & Dhariwal, 2021): ``alpha_bar(t) = f(t) / f(0)`` with
  ``f(t) = cos^2(((t / T + s) / (1 + s)) pi / 2)``, ``s = 0.008``, ``T = 1000`` training steps;
  each step's beta is the ratio of consecutive values, clipped at 0.999, and ``alpha_bar[t]`` their
  cumulative product: index 0 is one step of noise (about 1), index ``T - 1`` pure noise (about 0).
- **Training** predicts the clean sample: ``t ~ U{0..T-1}``,
  ``x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps``, loss ``||f(x_t, t) - x_0||^2``.
- **Sampling**: DDIM with eta = 0 in ``S`` steps on the trailing timesteps ``T - 1 - i T / S``
  (999, 799, 599, 399, 199 for 5), so the first step sees pure noise as training did at
  ``T - 1``. A step turns ``x0_hat = f(x_t, t)`` into ``eps_hat = (x_t - sqrt(ab_t) x0_hat) /
  sqrt(1 - ab_t)`` and ``x_t' = sqrt(ab_t') x0_hat + sqrt(1 - ab_t') eps_hat``; the last returns
  ``x0_hat``. Only the initial noise is random: a seeded ``torch.Generator`` fixes the result.
- **Denoiser** (DiT, Peebles & Xie 2023, AdaLN-Zero): one token per frame, Linear(noisy latent) +
  sine positions; each frame's condition is MLP(sine timestep embedding) + Linear(the frame's
  trackers) [+ Linear(the frame's upper latent)], and modulates that frame's token in every block
  (shift, scale and gate of attention and MLP; the gates start at zero, so a block starts as the
  identity). A final AdaLN and a zero-initialised Linear give ``x0_hat``. DiT conditions on one
  vector per sample; a per-frame condition keeps the trackers' timing in the modulation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mmar.layout import TRACKER_DIM
from mmar.models.checks import check_heads, check_sizes
from mmar.models.man import modulate
from mmar.models.transformer import sinusoidal_positions

COSINE_OFFSET = 0.008
MAX_BETA = 0.999
Denoise = Callable[[Tensor, Tensor], Tensor]  # (x_t [B, T, C], t [B]) -> x0_hat [B, T, C]


def cosine_alpha_bar(steps: int, offset: float = COSINE_OFFSET) -> Tensor:
    """``alpha_bar[t]``, ``t = 0 .. steps - 1``, of the cosine schedule (float32)."""
    if steps < 1:
        raise ValueError(f"cosine_alpha_bar: need at least 1 step, got {steps}")
    t = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + offset) / (1 + offset) * math.pi / 2).square()
    betas = (1 - f[1:] / f[:-1]).clamp(max=MAX_BETA)
    return torch.cumprod(1 - betas, dim=0).float()


def ddim_timesteps(train_steps: int, steps: int) -> list[int]:
    """The trailing DDIM timesteps, from ``train_steps - 1`` down (``steps`` of them)."""
    if not 1 <= steps <= train_steps:
        raise ValueError(f"DDIM: need 1 <= steps <= {train_steps}, got {steps}")
    return [round(train_steps - 1 - i * train_steps / steps) for i in range(steps)]


def add_noise(alpha_bar: Tensor, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
    """``x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) noise`` for ``x0 [B, ...]`` and ``t [B]``."""
    ab = alpha_bar[t].view(-1, *[1] * (x0.ndim - 1)).to(x0.dtype)
    return ab.sqrt() * x0 + (1 - ab).sqrt() * noise


def x0_loss(denoise: Denoise, alpha_bar: Tensor, x0: Tensor) -> Tensor:
    """The x0-prediction objective at a uniformly drawn timestep per sample (global RNG)."""
    t = torch.randint(len(alpha_bar), (len(x0),), device=x0.device)
    return F.mse_loss(denoise(add_noise(alpha_bar, x0, t, torch.randn_like(x0)), t), x0)


def ddim_sample(
    denoise: Denoise,
    alpha_bar: Tensor,
    shape: tuple[int, ...],
    steps: int,
    generator: torch.Generator | None = None,
    shared: bool = False,
) -> Tensor:
    """Deterministic DDIM (eta = 0) from noise drawn with ``generator`` (global RNG if None);
    ``shared``: one initial noise for every sample of the batch."""
    device, dtype = alpha_bar.device, alpha_bar.dtype  # the model's precision (float64 in tests)
    if shared:
        x = torch.randn((1, *shape[1:]), generator=generator, device=device, dtype=dtype)
        x = x.expand(shape)
    else:
        x = torch.randn(shape, generator=generator, device=device, dtype=dtype)
    timesteps = ddim_timesteps(len(alpha_bar), steps)
    for t, t_next in zip(timesteps, [*timesteps[1:], None], strict=True):
        x0 = denoise(x, torch.full((shape[0],), t, device=device, dtype=torch.long))
        if t_next is not None:
            ab, ab_next = alpha_bar[t], alpha_bar[t_next]
            eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
            x = ab_next.sqrt() * x0 + (1 - ab_next).sqrt() * eps
    return x0


@dataclass
class DenoiserConfig:
    latent_dim: int = 384  # the part tokenizer's code_dim
    cond_latent_dim: int = 0  # the lower body: the upper latent's size; 0: trackers only
    tracker_joints: int = 3
    tracker_dim: int = TRACKER_DIM
    window: int = 20
    width: int = 512
    depth: int = 12
    heads: int = 8
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    train_steps: int = 1000

    def __post_init__(self) -> None:
        check_heads(self)
        check_sizes(self, ("latent_dim", "tracker_joints", "tracker_dim", "window", "depth",
                           "train_steps"))  # fmt: skip
        if self.cond_latent_dim < 0:
            raise ValueError(
                f"DenoiserConfig: cond_latent_dim must be >= 0, got {self.cond_latent_dim}"
            )


def timestep_embedding(t: Tensor, dim: int) -> Tensor:
    """Sine/cosine features ``[B, dim]`` of (possibly fractional) timesteps ``t [B]``."""
    half = dim // 2
    frequency = torch.exp(-math.log(1e4) * torch.arange(half, device=t.device) / half)
    angles = t.float()[:, None] * frequency
    return F.pad(torch.cat([angles.sin(), angles.cos()], dim=-1), (0, dim - 2 * half))


class DiTBlock(nn.Module):
    """Pre-norm attention and MLP, each modulated (shift, scale) and gated by the condition."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Dropout(dropout),
            nn.Linear(hidden, width),
        )  # fmt: skip
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(cond).chunk(6, dim=-1)
        h = modulate(self.norm1(x), shift1, scale1)
        x = x + gate1 * self.attn(h, h, h, need_weights=False)[0]
        return x + gate2 * self.mlp(modulate(self.norm2(x), shift2, scale2))


class LatentDenoiser(nn.Module):
    """``denoiser(x_t [B, T, C], t [B], trackers [B, T, J, D], upper [B, T, Cu]) -> x0_hat``."""

    def __init__(self, config: DenoiserConfig):
        super().__init__()
        self.config = config
        width = config.width
        self.latent_in = nn.Linear(config.latent_dim, width)
        self.register_buffer(
            "positions", sinusoidal_positions(config.window, width), persistent=False
        )
        self.time_mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.tracker_in = nn.Linear(config.tracker_joints * config.tracker_dim, width)
        self.upper_in = None
        if config.cond_latent_dim:
            self.upper_in = nn.Linear(config.cond_latent_dim, width)
        self.blocks = nn.ModuleList(
            DiTBlock(width, config.heads, config.mlp_ratio, config.dropout)
            for _ in range(config.depth)
        )
        self.final_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.out = nn.Linear(width, config.latent_dim)
        for layer in (self.final_ada[1], self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        self.register_buffer("alpha_bar", cosine_alpha_bar(config.train_steps), persistent=False)

    def context(self, trackers: Tensor, upper: Tensor | None = None) -> Tensor:
        """The timestep-free part of the per-frame condition ``[B, T, width]`` (computed once per
        DDIM sampling, not once per step)."""
        c = self.config
        expected = (c.window, c.tracker_joints, c.tracker_dim)
        if trackers.ndim != 4 or tuple(trackers.shape[1:]) != expected:
            raise ValueError(
                f"LatentDenoiser: expected trackers [B, {', '.join(map(str, expected))}], "
                f"got {tuple(trackers.shape)}"
            )
        if (upper is None) != (self.upper_in is None):
            wanted = "an upper latent" if upper is None else "no upper latent"
            raise ValueError(f"LatentDenoiser: cond_latent_dim={c.cond_latent_dim} takes {wanted}")
        context = self.tracker_in(trackers.flatten(2))
        if upper is not None:
            if tuple(upper.shape[1:]) != (c.window, c.cond_latent_dim):
                raise ValueError(
                    f"LatentDenoiser: expected the upper latent [B, {c.window}, "
                    f"{c.cond_latent_dim}], got {tuple(upper.shape)}"
                )
            context = context + self.upper_in(upper)
        return context

    def denoise(self, x_t: Tensor, t: Tensor, context: Tensor) -> Tensor:
        """``x0_hat [B, T, C]`` of ``x_t`` at timesteps ``t [B]`` under a :meth:`context`."""
        expected = (self.config.window, self.config.latent_dim)
        if x_t.ndim != 3 or tuple(x_t.shape[1:]) != expected:
            raise ValueError(
                f"LatentDenoiser: expected latents [B, {expected[0]}, {expected[1]}], "
                f"got {tuple(x_t.shape)}"
            )
        cond = (
            context + self.time_mlp(timestep_embedding(t, self.config.width).to(context))[:, None]
        )
        x = self.latent_in(x_t) + self.positions
        for block in self.blocks:
            x = block(x, cond)
        shift, scale = self.final_ada(cond).chunk(2, dim=-1)
        return self.out(modulate(self.final_norm(x), shift, scale))

    def forward(
        self, x_t: Tensor, t: Tensor, trackers: Tensor, upper: Tensor | None = None
    ) -> Tensor:
        return self.denoise(x_t, t, self.context(trackers, upper))

    def loss(self, x0: Tensor, trackers: Tensor, upper: Tensor | None = None) -> Tensor:
        """The x0-prediction objective of clean latents ``x0 [B, T, C]``."""
        context = self.context(trackers, upper)
        return x0_loss(lambda x_t, t: self.denoise(x_t, t, context), self.alpha_bar, x0)

    def sample(
        self,
        trackers: Tensor,
        upper: Tensor | None = None,
        steps: int = 5,
        generator: torch.Generator | None = None,
        shared: bool = False,
    ) -> Tensor:
        """A latent ``[B, T, C]`` for the windows' trackers by DDIM in ``steps`` steps
        (``shared``: every window from the same initial noise)."""
        shape = (len(trackers), self.config.window, self.config.latent_dim)
        context = self.context(trackers, upper)
        denoise = lambda x_t, t: self.denoise(x_t, t, context)  # noqa: E731
        return ddim_sample(denoise, self.alpha_bar, shape, steps, generator, shared)
