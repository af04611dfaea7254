"""SAGE stage 4: the optional refiner, a unidirectional 2-layer GRU (hidden 512), residual.

The MRN's training (:class:`~mmar.stages.refiner.BaseRefinerStage`: its losses, clips and
validation) on the frozen SAGE predictor's online output instead of MotionMAR's: every training and
validation sequence goes once through DDIM upper -> DDIM lower -> the full-body decoder, the noise
drawn from ``seed`` as the test predictor draws it (``noise``, ``sample_steps``: conf ``eval.*``),
and is cached (:class:`~mmar.stages.predicted_inputs.PredictedInputs`). SAGE's refiner runs online,
hence ``bidirectional: false``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mmar.models.refiner import RefinerConfig
from mmar.models.sage.decoder import FullBodyDecoder, SagePredictor
from mmar.models.sage.diffusion import LatentDenoiser
from mmar.stages.base import DatasetInfo
from mmar.stages.config import AdamW, Fit, MultiStep
from mmar.stages.predicted_inputs import PredictedInputs
from mmar.stages.refiner import BaseRefinerStage, RefinerLoss


@dataclass
class SageRefinerSection:
    """``sage_refiner:``: the platform's MRN loss (MotionMAR's S1 release weights)."""

    _target_: str = "mmar.stages.sage.refiner.SageRefinerStage"
    model: RefinerConfig = field(default_factory=lambda: RefinerConfig(bidirectional=False))
    loss: RefinerLoss = field(default_factory=RefinerLoss)
    optim: AdamW = field(default_factory=AdamW)
    schedule: MultiStep = field(default_factory=lambda: MultiStep(milestones=[15], gamma=0.2))
    sample_steps: int = 5
    seed: int = 0  # the noise of the cached predictions it trains on
    noise: str = "fresh"
    clip_frames: int = 500
    fit: Fit = field(default_factory=lambda: Fit(epochs=50, batch_size=1, val_every=10))


class SageRefinerStage(BaseRefinerStage):
    Config = SageRefinerSection

    def __init__(
        self,
        config: dict | None,
        dataset: DatasetInfo | dict,
        sage_upper: LatentDenoiser,
        sage_lower: LatentDenoiser,
        sage_decoder: FullBodyDecoder,
        cache_dir: str | None = None,
    ):
        super().__init__(config, dataset)
        self.check_sizes(sage_decoder.config, "the decoder's config")
        c = self.config
        settings = {"sample_steps": c["sample_steps"], "seed": c["seed"], "noise": c["noise"]}
        self.inputs = PredictedInputs(
            lambda: SagePredictor(
                sage_upper, sage_lower, sage_decoder, c["sample_steps"], c["seed"], c["noise"]
            ),
            {"decoder": sage_decoder, "upper": sage_upper, "lower": sage_lower},
            settings, self.window, cache_dir,
        )  # fmt: skip
