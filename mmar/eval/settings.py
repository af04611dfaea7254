"""The ``eval:`` section every family shares (a family adds its test-time settings to it)."""

from __future__ import annotations

from dataclasses import dataclass, field

from mmar.eval.protocol import BATCH_WINDOWS


@dataclass
class Sampling:
    """How ``samples >= 2`` draws (docs/multimodality.md). MotionMAR: sample decoding at each
    temperature of ``taus``, over the ``top_k`` largest logits and the ``top_p`` nucleus, with the
    test decoding's guidance; SAGE ignores them (each draw starts from fresh diffusion noise)."""

    taus: list[float] = field(default_factory=lambda: [1.0])
    top_k: int = 0
    top_p: float = 1.0


@dataclass
class EvalSettings:
    protocol: str = "online"  # online (MotionMAR, SAGE) | offline (AGRoL)
    device: str = "auto"  # auto: the GPU when the trainer uses one, else cpu | cpu | cuda
    batch_windows: int = BATCH_WINDOWS
    gt_rotations: str = (
        "raw"  # raw: the stored axis-angle (published); targets: from the 6D targets
    )
    max_sequences: int | None = None
    # N >= 2: also draw N reconstructions of every test sequence (the record's multimodality
    # block, docs/multimodality.md); the published metrics stay those of the one evaluation
    samples: int = 1
    sampling: Sampling = field(default_factory=Sampling)
