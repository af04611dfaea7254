"""SAGE stage 3: the full-body decoder, fusing the upper and lower latents with the trackers.

``latents: sampled`` (the default) trains it on what it decodes at inference: each training
window's latents are sampled afresh by the frozen denoisers (DDIM, ``sample_steps`` steps, upper
then lower), so the decoder learns to turn their errors into a plausible body. This is why the
decoder is trained after both diffusion stages. ``latents: encoded`` trains it on the frozen part
tokenizers' latents of the ground truth instead (faster; it then meets sampled latents only at
inference).

Loss = ``rec`` x 6D reconstruction (the root weighted by ``root_weight``) + ``velocity`` x 6D
velocity + ``local_joints`` x root-relative FK joints + ``hands`` x the head-aligned wrists against
the wrist trackers (:func:`mmar.stages.sage.body_loss_terms`). Validation: ``val/loss`` over the
consecutive windows of every validation sequence, and the whole SAGE predictor on the first
``val_sequences`` sequences through the online protocol with every published metric (the noise
drawn from a fixed seed each time).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor

from mmar import losses
from mmar.models.sage.decoder import (
    FullBodyDecoder,
    FullBodyDecoderConfig,
    SagePredictor,
    sample_latents,
)
from mmar.models.sage.diffusion import LatentDenoiser
from mmar.models.sage.vqvae import SageTokenizers
from mmar.stages.base import DatasetInfo, Stage, sequence_windows
from mmar.stages.config import AdamW, Fit, LossWeights, MultiStep

LATENTS = ("sampled", "encoded")
VAL_SEED = 0


@dataclass
class BodyLoss(LossWeights):
    """Equal weights: the TMT stage's (velocity 10, joints 5, hands 5) cost the decoder rotation
    accuracy on sampled latents."""

    rec: float = 1.0
    root_weight: float = 1.0  # inside rec
    velocity: float = 1.0
    local_joints: float = 1.0
    hands: float = 1.0

    OPTIONS = ("root_weight",)


@dataclass
class SageDecoderSection:
    _target_: str = "mmar.stages.sage.decoder.SageDecoderStage"
    model: FullBodyDecoderConfig = field(default_factory=FullBodyDecoderConfig)
    loss: BodyLoss = field(default_factory=BodyLoss)
    optim: AdamW = field(default_factory=lambda: AdamW(lr=2.0e-4))
    schedule: MultiStep = field(default_factory=lambda: MultiStep(milestones=[60, 80]))
    latents: str = "sampled"  # sampled: by the frozen denoisers, as at inference | encoded
    sample_steps: int = 5  # conf: eval.sample_steps
    # validation runs the whole predictor on the fit.val_sequences sequences
    fit: Fit = field(default_factory=lambda: Fit(epochs=100, val_sequences=4, val_every=10))


class SageDecoderStage(Stage):
    Config = SageDecoderSection
    product = "decoder"

    def __init__(
        self,
        config: dict | None,
        dataset: DatasetInfo | dict,
        sage_vqvae: SageTokenizers,
        sage_upper: LatentDenoiser,
        sage_lower: LatentDenoiser,
    ):
        super().__init__(config, dataset)
        self.loss_weights = asdict(BodyLoss(**self.config["loss"]))
        self.latent_source, self.sample_steps = self.config["latents"], self.config["sample_steps"]
        if self.latent_source not in LATENTS:
            raise ValueError(
                f"SageDecoderStage: latents must be one of {LATENTS}, got {self.latent_source!r}"
            )
        self.freeze(upper=sage_upper, lower=sage_lower)
        if self.latent_source == "encoded":
            self.freeze(tokenizers=sage_vqvae)
        config = FullBodyDecoderConfig(**self.config["model"])
        self.check_sizes(
            config,
            tracker_dim=sage_upper.config.tracker_dim,
            latent_dim=sage_upper.config.latent_dim,
        )
        self.decoder = FullBodyDecoder(config)
        # A plain attribute, not a submodule: the predictor wraps the live decoder.
        self.validate_with(
            SagePredictor(self.upper, self.lower, self.decoder, self.sample_steps, seed=VAL_SEED)
        )

    # --- training ----------------------------------------------------------------------------

    @torch.no_grad()
    def latents(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The ``(upper, lower)`` latents the decoder is trained on, for a batch of windows."""
        if self.latent_source == "sampled":  # fresh noise from the global RNG
            return sample_latents(self.upper, self.lower, batch["trackers"], self.sample_steps)
        return tuple(
            tokenizer.latent(batch["targets"], batch["trackers"])
            for tokenizer in (self.tokenizers.upper, self.tokenizers.lower)
        )

    def _loss(self, split: str, batch: dict[str, Tensor]) -> Tensor:
        pred = self.decoder(*self.latents(batch), batch["trackers"])
        terms = losses.body_terms(
            pred, batch, self.loss_weights, self.skeleton, self.tracked_joints
        )
        total = sum(self.loss_weights[name] * term for name, term in terms.items())
        self.log_terms(split, total, terms, len(pred))
        return total

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        return self._loss("train", batch)

    # --- validation: whole sequences ---------------------------------------------------------

    def on_validation_epoch_start(self) -> None:
        self.evaluator.predictor.reseed()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        windows = sequence_windows(batch, self.window, ("targets", "trackers", "positions"))
        if len(windows["targets"]):
            self._loss("val", windows)
        self.evaluator.update(self.val_metrics, batch)
