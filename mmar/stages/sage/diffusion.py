"""SAGE stage 2: a part's latent denoiser (``part: upper`` or ``part: lower``) on random windows.

Each training window is encoded by the frozen part tokenizers into its standardised latent
(:mod:`mmar.models.sage.vqvae`); the denoiser learns to recover it from a noised copy at a uniform
timestep (x0-prediction, MSE; :mod:`mmar.models.sage.diffusion`), conditioned on the window's
trackers and, for the lower body, on the **ground-truth** upper latent. At inference the lower
denoiser gets the upper denoiser's sample instead; the lower stage therefore takes the upper
stage as upstream and validates that chain too.

Validation on the consecutive windows of each validation sequence: ``val/loss`` (the training
objective), ``val/sample_mse`` (the DDIM sample of ``sample_steps`` steps against the encoded
latent, the lower body conditioned on the encoded upper latent) and, for the lower body,
``val/chained_mse`` (conditioned on the upper denoiser's sample, as at inference). The noise is
seeded per validation run, so the numbers are comparable from epoch to epoch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from mmar.models.sage.diffusion import DenoiserConfig, LatentDenoiser, ddim_timesteps
from mmar.models.sage.vqvae import SageTokenizers
from mmar.stages.base import DatasetInfo, Stage, sequence_windows
from mmar.stages.config import AdamW, Fit, MultiStep

PARTS = ("upper", "lower")
VAL_SEED = 0


@dataclass
class SageDiffusionSection:
    """``sage_diffusion:``, both denoisers' (the stages sage_upper and sage_lower set ``part``);
    the loss is the x0-prediction MSE, with no options."""

    _target_: str = "mmar.stages.sage.diffusion.SageDiffusionStage"
    part: str = "upper"  # lower: conditioned on the trackers and the upper latent
    model: DenoiserConfig = field(default_factory=DenoiserConfig)
    optim: AdamW = field(default_factory=lambda: AdamW(lr=1.0e-4, weight_decay=0.0))
    schedule: MultiStep = field(default_factory=lambda: MultiStep(milestones=[150]))
    sample_steps: int = 5  # DDIM steps of validation (conf: eval.sample_steps)
    fit: Fit = field(default_factory=lambda: Fit(epochs=200, val_sequences=8, val_every=10))


class SageDiffusionStage(Stage):
    Config = SageDiffusionSection
    product = "denoiser"

    def __init__(
        self,
        config: dict | None,
        dataset: DatasetInfo | dict,
        sage_vqvae: SageTokenizers,
        sage_upper: LatentDenoiser | None = None,
    ):
        super().__init__(config, dataset)
        part, self.sample_steps = self.config["part"], int(self.config["sample_steps"])
        if part not in PARTS:
            raise ValueError(f"SageDiffusionStage: part must be one of {PARTS}, got {part!r}")
        if (part == "lower") != (sage_upper is not None):
            raise ValueError(
                "SageDiffusionStage: the lower body conditions on the upper denoiser "
                f"(sage_upper) and the upper body on none; got part={part!r}"
            )
        tok = sage_vqvae.config
        self.check_sizes(tok, "the tokenizers' config")
        # the part fixes the condition: the lower body takes the upper latent (sage_lower.model
        # interpolates sage_upper.model, so this one field is the part's, not the config's)
        cond = tok.code_dim if part == "lower" else 0
        config = DenoiserConfig(**{**self.config["model"], "cond_latent_dim": cond})
        self.check_sizes(config, tracker_dim=tok.tracker_dim, latent_dim=tok.code_dim)
        ddim_timesteps(config.train_steps, self.sample_steps)  # a bad step count fails here
        self.denoiser = LatentDenoiser(config)
        self.part = part
        self.freeze(tokenizers=sage_vqvae)
        if part == "lower":
            if sage_upper.config.latent_dim != tok.code_dim:
                raise ValueError(
                    f"SageDiffusionStage: the upper denoiser makes "
                    f"{sage_upper.config.latent_dim}-value latents, the tokenizers {tok.code_dim}"
                )
            self.freeze(upper=sage_upper)

    # --- training ----------------------------------------------------------------------------

    @torch.no_grad()
    def latents(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """The windows' encoded latent of this part and, for the lower body, the upper one."""
        upper = self.tokenizers.upper.latent(batch["targets"], batch["trackers"])
        if self.part == "upper":
            return upper, None
        return self.tokenizers.lower.latent(batch["targets"], batch["trackers"]), upper

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        x0, upper = self.latents(batch)
        loss = self.denoiser.loss(x0, batch["trackers"], upper)
        self.log("train/loss", loss, batch_size=len(x0), prog_bar=True)
        return loss

    # --- validation: the consecutive windows of whole sequences ------------------------------

    def on_validation_epoch_start(self) -> None:
        self.val_generator = torch.Generator(self.device).manual_seed(VAL_SEED)

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        windows = sequence_windows(batch, self.window, ("targets", "trackers"))
        count = len(windows["targets"])
        if not count:
            return
        x0, upper = self.latents(windows)
        trackers = windows["trackers"]
        values = {"loss": self.denoiser.loss(x0, trackers, upper)}
        sample = self.denoiser.sample(trackers, upper, self.sample_steps, self.val_generator)
        values["sample_mse"] = F.mse_loss(sample, x0)
        if self.part == "lower":
            sampled_upper = self.upper.sample(trackers, None, self.sample_steps, self.val_generator)
            chained = self.denoiser.sample(
                trackers, sampled_upper, self.sample_steps, self.val_generator
            )
            values["chained_mse"] = F.mse_loss(chained, x0)
        self.log_dict({f"val/{k}": v for k, v in values.items()}, batch_size=count)
