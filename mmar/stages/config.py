"""The parts of a stage's config section that every stage shares, as dataclasses (the one place
their defaults live; Hydra checks every key and type against them, see :mod:`mmar.families`).

A stage's section is ``model`` (the network's own dataclass, :mod:`mmar.models`), ``loss`` (the
stage's weights), ``optim`` and ``schedule`` (``_partial_`` targets: an optimiser and a scheduler
built around the stage's parameters), ``fit`` (the Trainer's schedule and cadence) and the stage's
own fields. What :data:`CADENCE` names is how often to log and checkpoint: it never changes the
trained weights, so the stage cache key leaves it out. Validation does: every validation run draws
from the global random number generator (the DataLoader's base seed; SAGE's decoder samples
latents), which shifts the training's later draws, so ``val_every`` and ``val_sequences`` are
hashed.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from omegaconf import OmegaConf

CADENCE = ("log_every", "checkpoint_every_steps", "checkpoint_every_minutes")


@dataclass
class AdamW:
    _target_: str = "torch.optim.AdamW"
    _partial_: bool = True
    lr: float = 1.0e-4
    weight_decay: float = 1.0e-4
    betas: tuple[float, float] = (0.9, 0.999)
    # torch's fused kernel: one pass over each parameter instead of about ten elementwise calls,
    # 6-7x faster on the CPU at the released sizes (17.6 against 110 ms a MAN step). null: fused
    # under bf16, where the step rounds differently anyway; float32 keeps the per-parameter loop,
    # which trained the shipped records (it rounds differently from the fused kernel).
    fused: bool | None = None


def optimizer(optim: Mapping[str, Any], groups: Any, precision: str) -> torch.optim.Optimizer:
    """The ``optim`` section's optimiser over ``groups`` for a stage trained in Lightning's
    ``precision``, an AdamW's ``fused: null`` resolved (:class:`AdamW`)."""
    from hydra.utils import instantiate

    options = dict(optim)
    if "fused" in options and options["fused"] is None:
        options["fused"] = str(precision).startswith("bf16")
    return instantiate(options, _convert_="all")(groups)


@dataclass
class MultiStep:
    """The learning rate times ``gamma`` at each epoch of ``milestones``."""

    _target_: str = "torch.optim.lr_scheduler.MultiStepLR"
    _partial_: bool = True
    milestones: list[int] = field(default_factory=list)
    gamma: float = 0.1


@dataclass
class WarmupHoldDecay:
    """Per optimizer step (VAR's ``lin0``): :class:`WarmupHoldDecayLR`."""

    _target_: str = "mmar.stages.config.WarmupHoldDecayLR"
    _partial_: bool = True
    warmup_epochs: float = 10
    warmup_start: float = 0.005
    hold_fraction: float = 0.05
    final_factor: float = 0.1


@dataclass
class Fit:
    """The Trainer's side of a stage: how long, in what batches and precision, and the cadence."""

    epochs: int = 1
    batch_size: int = 512
    windows_per_sequence: int = 500  # an "epoch" = this many random windows per training sequence
    grad_clip: float | None = None
    precision: str | None = None  # null: the trainer's (conf/trainer)
    # torch.compile the trained network's forward (docs/speed.md): MAN's bf16 step 1.15x faster
    # on the 2-core CPU, float32 1.00x, after 40-55 s of compilation (more for eval mode).
    # Compiled kernels round differently, so a stage's key hashes it when it is on.
    compile: bool = False
    val_sequences: int | None = None  # null: every validation sequence
    val_every: int = 1  # validate every n epochs
    log_every: int = 10  # log training metrics every n steps
    # Resuming: a checkpoint at every epoch's end, and within epochs every n steps and every n
    # minutes of wall time (null: never); a killed stage resumes exactly (mmar.data.resumable).
    checkpoint_every_steps: int | None = None
    checkpoint_every_minutes: float | None = 10.0


@dataclass
class LossWeights:
    """A stage's loss weights: a term whose weight is 0 is not computed. Subclasses list the terms;
    fields of ``OPTIONS`` are settings, not weights."""

    OPTIONS = ()

    def __post_init__(self) -> None:
        weights = self.weights()
        negative = {k: v for k, v in weights.items() if v < 0}
        if negative:
            raise ValueError(f"{type(self).__name__}: loss weights must be >= 0, got {negative}")
        if weights and not any(weights.values()):
            raise ValueError(f"{type(self).__name__}: every loss term has weight 0: {weights}")

    def weights(self) -> dict[str, float]:
        return {k: v for k, v in asdict(self).items() if k not in self.OPTIONS}


class WarmupHoldDecayLR(torch.optim.lr_scheduler.LambdaLR):
    """Linear from ``warmup_start`` to 1 over ``warmup_epochs``, 1 for ``hold_fraction`` of the
    remaining steps, then linear down to ``final_factor`` at the last step (docs/model.md)."""

    per_step = True  # stepped every optimizer step; built with the run's step count

    def __init__(
        self, optimizer, total_steps: int, epochs: int, warmup_epochs: float = 10, **shape
    ):
        warmup = round(warmup_epochs * total_steps / epochs)
        super().__init__(optimizer, WarmupHoldDecayFactor(total_steps, warmup, **shape))


@dataclass
class WarmupHoldDecayFactor:
    """The factor per step; a callable object rather than a closure: LambdaLR checkpoints its fields."""

    total_steps: int
    warmup_steps: int
    warmup_start: float  # the defaults: WarmupHoldDecay (the config's)
    hold_fraction: float
    final_factor: float

    def __post_init__(self) -> None:
        if self.total_steps < 1 or self.warmup_steps < 0 or not 0 <= self.hold_fraction < 1:
            raise ValueError(
                f"WarmupHoldDecay: need total_steps >= 1, warmup_steps >= 0 and "
                f"0 <= hold_fraction < 1, got {self.total_steps}, {self.warmup_steps}, "
                f"{self.hold_fraction}"
            )

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return self.warmup_start + (1 - self.warmup_start) * step / self.warmup_steps
        progress = (step - self.warmup_steps) / max(self.total_steps - 1 - self.warmup_steps, 1)
        if progress < self.hold_fraction:
            return 1.0
        remaining = (1 - min(progress, 1.0)) / (1 - self.hold_fraction)
        return self.final_factor + (1 - self.final_factor) * remaining


def section(schema: type, given: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``given`` over the defaults of the section dataclass ``schema``, as plain values; an
    unknown key or a wrong type is refused by OmegaConf with the key's full name."""
    merged = OmegaConf.merge(OmegaConf.structured(schema), given or {})
    return OmegaConf.to_container(merged, resolve=True)
