"""The ``eval:`` section every family shares (a family adds its test-time settings to it)."""

from __future__ import annotations

from dataclasses import dataclass

from mmar.eval.protocol import BATCH_WINDOWS


@dataclass
class EvalSettings:
    protocol: str = "online"  # online (MotionMAR, SAGE) | offline (AGRoL)
    device: str = "auto"  # auto: the GPU when the trainer uses one, else cpu | cpu | cuda
    batch_windows: int = BATCH_WINDOWS
    gt_rotations: str = (
        "raw"  # raw: the stored axis-angle (published); targets: from the 6D targets
    )
    max_sequences: int | None = None
