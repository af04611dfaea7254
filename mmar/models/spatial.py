"""MotionMAR(Spatial): the token hierarchy over body parts instead of time (ablation ``spatial``).

The paper's appendix variant generates the skeleton from root to torso to limbs to hands. Here the
levels are, by default, the root {0}, the torso {3, 6, 9, 12, 15} (the kinematic chain from the root
to the head), the limbs (the 14 other joints) and the hands {20, 21}: a partition of the 22 joints.
Every level has ``T`` tokens, one per frame, so MAN runs unchanged with ``scales = (T,) * K``: the
block-causal mask over the ``K`` levels (``4 T = 80`` positions), the cumulative ``f_hat`` of levels
``<= k`` as the inputs of level ``k + 1`` (identity resampling), and SAC's features, all at the full
window, added alike to every level's tokens (the level embedding tells the levels apart).

Design (the paper gives no detail beyond the order of the parts):

- Targets. Level ``k``'s target is the encoder applied to the motion with the joints of finer levels
  replaced by a learned placeholder (initialised to the identity rotation, the rest pose). The
  encoder is the temporal tokenizer's, shared by all levels, so the last level's target is exactly
  the temporal tokenizer's latent, and level ``k``'s target provably depends on the joints of levels
  ``<= k`` only.
- Residual quantisation across levels. Level ``k`` quantises its target minus the cumulative
  ``f_hat`` of the coarser levels (what they left unexplained) against ONE codebook shared by the
  levels (MAN has one head and decodes codes without knowing the level); its code vectors pass
  through the level's ``phi`` (as the temporal quantiser, but with nothing to upsample) and are
  added to ``f_hat``. The VQ loss is per level on the cumulative ``f_hat`` against that level's
  target, averaged over levels.
- Per-level reconstruction. Only the last level's target reaches the decoder (straight-through), so
  nothing else would stop a coarse level's target from collapsing onto a constant code. Each coarser
  level's cumulative ``f_hat`` (straight-through to its own target) is therefore also decoded, and
  the 6D SmoothL1 on the joints of levels ``<= k`` (the finer joints left free), averaged over the
  coarse levels, is ``TokenizerOutput.level_loss`` (the stage's ``loss.levels`` term). The decoder
  and its tracker input are the temporal tokenizer's; inference decodes the last level only.

The continuous (``continuous_ae``) form is not provided: the spatial variant is a VQ tokenizer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mmar.body import GROUPS, PARENTS
from mmar.body.rotations import identity_6d
from mmar.layout import ROT6D
from mmar.models.quantizer import MultiScaleQuantizer, QuantizerConfig, QuantizerOutput
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig, TokenizerOutput


def chain_to_root(joint: int) -> tuple[int, ...]:
    """``joint`` and its ancestors, the root excluded, in index order."""
    chain = []
    while PARENTS[joint] != -1:
        chain.append(joint)
        joint = PARENTS[joint]
    return tuple(sorted(chain))


TORSO = chain_to_root(GROUPS["head"][0])
LIMBS = tuple(j for j in GROUPS["all"] if j not in {*GROUPS["root"], *TORSO, *GROUPS["hands"]})
# The joint sets a level may name: the body groups and the two parts of the spatial hierarchy.
LEVEL_GROUPS = MappingProxyType({**GROUPS, "torso": TORSO, "limbs": LIMBS})
DEFAULT_LEVELS = ("root", "torso", "limbs", "hands")


def resolve_levels(levels: Sequence, num_joints: int) -> tuple[tuple[int, ...], ...]:
    """Levels given as group names (``LEVEL_GROUPS``) or joint lists -> joint tuples; each joint of
    ``range(num_joints)`` must belong to exactly one level."""
    resolved = []
    for level in levels:
        if isinstance(level, str):
            if level not in LEVEL_GROUPS:
                raise ValueError(
                    f"levels: unknown joint group {level!r}; known: {list(LEVEL_GROUPS)}"
                )
            level = LEVEL_GROUPS[level]
        resolved.append(tuple(sorted(int(j) for j in level)))
    joints = [j for level in resolved for j in level]
    repeated = sorted({j for j in joints if joints.count(j) > 1})
    missing = sorted(set(range(num_joints)) - set(joints))
    unknown = sorted(set(joints) - set(range(num_joints)))
    if repeated or missing or unknown or len(resolved) < 2 or not all(resolved):
        raise ValueError(
            f"levels must split the {num_joints} joints into at least 2 non-empty levels, each "
            f"joint in exactly one: got {resolved} (repeated {repeated}, missing {missing}, "
            f"out of range {unknown})"
        )
    return tuple(resolved)


def field_values(config: QuantizerConfig, cls: type) -> dict:
    """``config``'s values of the fields of the dataclass ``cls`` (one of its bases)."""
    return {f.name: getattr(config, f.name) for f in fields(cls)}


@dataclass
class SpatialQuantizerConfig(QuantizerConfig):
    """``scales``: one full-window length per level, ``(T,) * K``; the other fields as temporal."""

    scales: tuple[int, ...] = (20, 20, 20, 20)

    def __post_init__(self) -> None:
        self.scales = tuple(int(s) for s in self.scales)
        if len(self.scales) < 2 or len(set(self.scales)) != 1:
            raise ValueError(
                f"SpatialQuantizerConfig.scales must be K >= 2 equal lengths, got {self.scales}"
            )
        if self.continuous:
            raise ValueError("SpatialQuantizerConfig: the spatial hierarchy has no continuous form")
        # Every other field means what it means for a one-scale temporal quantiser.
        QuantizerConfig(**{**field_values(self, QuantizerConfig), "scales": self.scales[:1]})


@dataclass
class SpatialQuantizerOutput(QuantizerOutput):
    levels: Tensor  # [K, B, T, C]: f_hat of levels <= k, straight-through to level k's target


class SpatialQuantizer(MultiScaleQuantizer):
    """Residual quantisation over levels, each with its own target ``f [K, B, T, C]``.

    The step-by-step API of MAN (``codes``, ``add_scale``, ``next_input``, ``indices_to_fhat``,
    ``next_scale_inputs``, ``logits_to_codes``, ``logits_to_fhat``) is the temporal quantiser's:
    with every scale at the window its resampling is the identity.
    """

    def __init__(self, config: SpatialQuantizerConfig):
        super().__init__(config)
        self.labels = tuple(f"level{k + 1}" for k in range(self.num_scales))

    def forward(self, f: Tensor) -> SpatialQuantizerOutput:
        residuals, indices, f_hats = self._residual_loop(f)
        f_hats = torch.stack(f_hats)
        beta = self.config.beta
        vq_loss = beta * F.mse_loss(f_hats.detach(), f) + F.mse_loss(f_hats, f.detach())
        levels = f_hats.detach() + (f - f.detach())
        stats = self._track(indices, residuals)
        return SpatialQuantizerOutput(levels[-1], vq_loss, indices, stats, levels)

    def _residual_loop(self, f: Tensor) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
        """Per level: its target minus the coarser levels' f_hat, its indices, its f_hat."""
        expected = (self.num_scales, self.scales[-1], self.config.code_dim)
        if f.ndim != 4 or (f.shape[0], *f.shape[2:]) != expected:
            raise ValueError(
                f"SpatialQuantizer: expected per-level targets [{expected[0]}, B, {expected[1]}, "
                f"{expected[2]}], got {tuple(f.shape)}"
            )
        f_hat = torch.zeros_like(f[0])
        residuals, indices, f_hats = [], [], []
        for k in range(self.num_scales):
            residual = f[k].detach() - f_hat.detach()
            index = self._nearest(residual)
            f_hat = self.add_scale(k, f_hat, self.codes(index))
            residuals.append(residual)
            indices.append(index)
            f_hats.append(f_hat)
        return residuals, indices, f_hats


@dataclass
class SpatialTokenizerConfig(TokenizerConfig):
    """The temporal tokenizer's fields; ``levels`` (group names or joint lists, coarse to fine) and
    ``scales = (window,) * len(levels)`` define the hierarchy."""

    scales: tuple[int, ...] = (20, 20, 20, 20)
    hierarchy: str = "spatial"
    levels: Any = DEFAULT_LEVELS  # resolved to joint tuples, coarse to fine

    def __post_init__(self) -> None:
        if self.hierarchy != "spatial":
            raise ValueError(
                f"SpatialTokenizerConfig: hierarchy must be 'spatial', got {self.hierarchy!r}"
            )
        self.levels = resolve_levels(self.levels, self.num_joints)
        self.scales = tuple(int(s) for s in self.scales)
        expected = (self.window,) * len(self.levels)
        if self.scales != expected:
            raise ValueError(
                f"SpatialTokenizerConfig: {len(self.levels)} levels at the full window of "
                f"{self.window} frames need scales {list(expected)}, got {list(self.scales)}"
            )
        # The network fields are checked as those of a one-scale temporal tokenizer.
        temporal = {"scales": (self.window,), "hierarchy": "temporal", "levels": None}
        TokenizerConfig(**{**field_values(self, TokenizerConfig), **temporal})
        self.quantizer_config()  # and the quantiser's, which refuses continuous=True

    def quantizer_config(self) -> SpatialQuantizerConfig:
        return SpatialQuantizerConfig(**field_values(self, QuantizerConfig))


class SpatialTokenizer(MotionTokenizer):
    """The temporal tokenizer's encoder and decoder around the level hierarchy (see the module)."""

    quantizer_class = SpatialQuantizer

    def __init__(self, config: SpatialTokenizerConfig):
        super().__init__(config)
        num_levels, num_joints = len(config.levels), config.num_joints
        member = torch.zeros(num_levels, num_joints, dtype=torch.bool)
        for k, level in enumerate(config.levels):
            member[k, list(level)] = True
        # visible[k]: the joints of levels <= k, the ones level k's target sees.
        self.register_buffer("visible", member.cumsum(0).bool(), persistent=False)
        self.placeholder = nn.Parameter(identity_6d(num_joints))

    def forward(self, motion: Tensor, trackers: Tensor | None = None) -> TokenizerOutput:
        quantized = self.quantizer(self._latents(motion))
        recon = self.decode(quantized.f_hat, trackers)
        level_loss = self._level_loss(quantized.levels[:-1], motion, trackers)
        return TokenizerOutput(
            recon, quantized.vq_loss, quantized.indices, quantized.f_hat, quantized.stats,
            level_loss,
        )  # fmt: skip

    def _latents(self, motion: Tensor) -> Tensor:
        """Per-level targets ``[K, B, T, C]``: the encoder sees the joints of levels ``<= k``."""
        self._check_window(motion, (self.config.num_joints, ROT6D), "motion")
        visible = self.visible[:, None, None, :, None]  # [K, 1, 1, 22, 1]
        masked = torch.where(visible, motion, self.placeholder)  # [K, B, T, 22, 6]
        latents = self.to_code(self.encoder(masked.flatten(0, 1).flatten(2)))
        return latents.unflatten(0, masked.shape[:2])

    def _level_loss(self, f_hats: Tensor, motion: Tensor, trackers: Tensor | None) -> Tensor:
        """6D SmoothL1 of each coarse level's decoded ``f_hat`` on its visible joints, averaged."""
        coarse = len(f_hats)
        tracks = None if trackers is None else trackers.repeat(coarse, 1, 1, 1)
        recon = self.decode(f_hats.flatten(0, 1), tracks).unflatten(0, (coarse, -1))
        error = F.smooth_l1_loss(recon, motion.expand_as(recon), reduction="none", beta=1.0)
        per_joint = error.mean(dim=(1, 2, 4))  # [K - 1, 22]
        visible = self.visible[:coarse].to(per_joint.dtype)
        return ((per_joint * visible).sum(-1) / visible.sum(-1)).mean()
