"""Scale-Aware Control (SAC): the trackers aligned to every temporal scale of MAN (docs/model.md).

The trackers of a window are embedded (Linear over the joint-major ``J * 18`` values) and passed
through two temporal convolutions; the features are then resampled linearly to each scale's length
and added to that scale's token inputs, so a token at a coarse scale sees the trackers at its own
temporal resolution. The AdaLN condition is a learned start token plus the mean over all ``L``
scale-aligned positions (scales weigh by their length, 5:10:20).

Modes (the published model and two ablations of docs/model.md):

- ``latent`` (published): resample the convolutional features.
- ``raw`` (``raw_multiscale``): resample the raw tracker signals to each scale, then run the same
  encoder at each scale (one shared encoder, so the ablation keeps the parameter count).
- ``none`` (``no_sac``): no per-scale path; the condition is the start token plus the encoder
  features pooled over the ``T`` frames, one vector shared by every scale.

Condition dropout (training only): per sample, with probability ``cond_dropout``, every SAC feature
(token path and pooled condition) is zeroed; the start token stays. That is the unconditional
branch of classifier-free guidance.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mmar.layout import TRACKER_DIM
from mmar.models.quantizer import resample

SAC_MODES = ("latent", "raw", "none")


@dataclass
class SACConfig:
    tracker_joints: int = 3
    width: int = 512
    scales: tuple[int, ...] = (5, 10, 20)
    mode: str = "latent"
    cond_dropout: float = 0.1
    tracker_dim: int = TRACKER_DIM  # values per tracker: 18, or 19 with a device validity mask

    def __post_init__(self) -> None:
        self.scales = tuple(int(t) for t in self.scales)
        if self.mode not in SAC_MODES:
            raise ValueError(f"SACConfig: mode must be one of {SAC_MODES}, got {self.mode!r}")
        if not self.scales or any(t < 1 for t in self.scales):
            raise ValueError(f"SACConfig: scales must be positive lengths, got {self.scales}")
        if not 0.0 <= self.cond_dropout < 1.0:
            raise ValueError(f"SACConfig: cond_dropout must be in [0, 1), got {self.cond_dropout}")

    @property
    def window(self) -> int:
        return self.scales[-1]


@dataclass
class Control:
    """Per-position features ``[B, L, W]`` (None in mode ``none``) and the condition ``[B, W]``."""

    tokens: Tensor | None
    cond: Tensor


class TrackerEncoder(nn.Module):
    """``[B, T, J * 18]`` -> ``[B, T, W]``: Linear, then Conv1d k3, ReLU, Conv1d k3 over time."""

    def __init__(self, in_dim: int, width: int) -> None:
        super().__init__()
        self.embed = nn.Linear(in_dim, width)
        self.temporal = nn.Sequential(
            nn.Conv1d(width, width, 3, padding=1),
            nn.ReLU(),
            nn.Conv1d(width, width, 3, padding=1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.temporal(self.embed(x).transpose(1, 2)).transpose(1, 2)


class ScaleAlign(nn.Module):
    """The per-scale path: a ``[B, T, D]`` sequence resampled to each scale's length."""

    def __init__(self, scales: tuple[int, ...]) -> None:
        super().__init__()
        self.scales = scales

    def forward(self, x: Tensor) -> list[Tensor]:
        return [resample(x, t) for t in self.scales]


class ScaleAwareControl(nn.Module):
    def __init__(self, config: SACConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = TrackerEncoder(config.tracker_joints * config.tracker_dim, config.width)
        self.start = nn.Parameter(torch.zeros(config.width))
        self.align = ScaleAlign(config.scales) if config.mode != "none" else None

    @property
    def num_positions(self) -> int:
        return sum(self.config.scales)

    def forward(self, trackers: Tensor, drop: Tensor | None = None) -> Control:
        """``trackers [B, T, J, 18]``; ``drop [B]`` (bool) selects the unconditional branch.

        Without ``drop``, samples are dropped at random in training mode only.
        """
        x = self._flatten(trackers)
        keep = self._keep(x, drop)
        if self.align is None:
            pooled = self.encoder(x).mean(dim=1) * keep[:, 0]
            return Control(tokens=None, cond=self.start + pooled)
        if self.config.mode == "latent":
            per_scale = self.align(self.encoder(x))
        else:
            per_scale = [self.encoder(raw) for raw in self.align(x)]
        tokens = torch.cat(per_scale, dim=1) * keep
        return Control(tokens=tokens, cond=self.start + tokens.mean(dim=1))

    def _flatten(self, trackers: Tensor) -> Tensor:
        expected = (self.config.window, self.config.tracker_joints, self.config.tracker_dim)
        if trackers.ndim != 4 or tuple(trackers.shape[1:]) != expected:
            raise ValueError(
                f"ScaleAwareControl: trackers must be [B, {', '.join(map(str, expected))}], "
                f"got {list(trackers.shape)}"
            )
        return trackers.flatten(2)

    def _keep(self, x: Tensor, drop: Tensor | None) -> Tensor:
        batch = x.shape[0]
        if drop is None:
            if self.training and self.config.cond_dropout > 0:
                drop = torch.rand(batch, device=x.device) < self.config.cond_dropout
            else:
                drop = torch.zeros(batch, dtype=torch.bool, device=x.device)
        elif drop.shape != (batch,) or drop.dtype != torch.bool:
            raise ValueError(
                f"ScaleAwareControl: drop must be a bool tensor of shape [{batch}], "
                f"got {drop.dtype} {list(drop.shape)}"
            )
        return (~drop).to(x.dtype)[:, None, None]
