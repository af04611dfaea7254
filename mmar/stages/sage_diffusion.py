"""SAGE stage 2: a part's latent denoiser (``part: upper`` or ``part: lower``) on random windows.

Each training window is encoded by the frozen part tokenizers into its standardised latent
(:mod:`mmar.models.sage_vqvae`); the denoiser learns to recover it from a noised copy at a uniform
timestep (x0-prediction, MSE; :mod:`mmar.models.sage_diffusion`), conditioned on the window's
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

import torch
import torch.nn.functional as F
from torch import Tensor

from mmar.models.sage_diffusion import DenoiserConfig, LatentDenoiser, ddim_timesteps
from mmar.stages.common import check_data, export_model, with_defaults
from mmar.stages.sage import (
    DENOISER_KIND,
    OPTIM_DEFAULTS,
    FrozenUpstream,
    adamw_multistep,
    data_sizes,
    load_denoiser,
    load_tokenizers,
    model_config,
    sequence_windows,
)
from mmar.utils import plain

PARTS = ("upper", "lower")
VAL_SEED = 0


class SageDiffusionStage(FrozenUpstream):
    def __init__(
        self,
        model: dict,
        loss: dict,
        optim: dict,
        data: dict,
        part: str,
        sage_vqvae_path: str,
        sage_upper_path: str | None = None,
        sample_steps: int = 5,
    ):
        super().__init__()
        model, loss, optim, data = (dict(plain(x)) for x in (model, loss, optim, data))
        check_data("SageDiffusionStage", data)
        with_defaults("SageDiffusionStage", "loss", loss, {})  # the x0 MSE has no options
        self.optim_config = with_defaults("SageDiffusionStage", "optim", optim, OPTIM_DEFAULTS)
        if part not in PARTS:
            raise ValueError(f"SageDiffusionStage: part must be one of {PARTS}, got {part!r}")
        if (part == "lower") != (sage_upper_path is not None):
            raise ValueError(
                "SageDiffusionStage: the lower body conditions on the upper denoiser "
                f"(sage_upper_path) and the upper body on none; got part={part!r}, "
                f"sage_upper_path={sage_upper_path!r}"
            )
        self.save_hyperparameters({
            "model": model, "loss": loss, "optim": optim, "data": data, "part": part,
            "sage_vqvae_path": str(sage_vqvae_path), "sample_steps": sample_steps,
            "sage_upper_path": None if sage_upper_path is None else str(sage_upper_path),
        })  # fmt: skip

        self.tokenizers = load_tokenizers(sage_vqvae_path)
        tok = self.tokenizers.config
        given = {
            **data_sizes(data), "tracker_dim": tok.tracker_dim, "latent_dim": tok.code_dim,
            "cond_latent_dim": tok.code_dim if part == "lower" else 0,
        }  # fmt: skip
        if (tok.tracker_joints, tok.window) != (given["tracker_joints"], given["window"]):
            raise ValueError(
                f"SageDiffusionStage: the tokenizers {sage_vqvae_path} take {tok.tracker_joints} "
                f"trackers and {tok.window}-frame windows; the data has tracked joints "
                f"{data['tracked_joints']} and window {data['window']}"
            )
        config = model_config("SageDiffusionStage", DenoiserConfig, model, given)
        ddim_timesteps(config.train_steps, sample_steps)  # a bad step count fails here, not later
        self.denoiser = LatentDenoiser(config)
        self.part, self.sample_steps, self.window = part, sample_steps, tok.window
        self.frozen = ("tokenizers",)
        if part == "lower":
            self.upper = load_denoiser(sage_upper_path)
            if self.upper.config.latent_dim != tok.code_dim:
                raise ValueError(
                    f"SageDiffusionStage: the upper denoiser {sage_upper_path} makes "
                    f"{self.upper.config.latent_dim}-value latents, the tokenizers {tok.code_dim}"
                )
            self.frozen = ("tokenizers", "upper")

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

    def configure_optimizers(self):
        return adamw_multistep(self.denoiser.parameters(), self.optim_config)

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

    # --- the stage's product -----------------------------------------------------------------

    def export(self) -> dict:
        """What the pipeline saves as the stage's ``model.pt`` (the denoiser only)."""
        return export_model(DENOISER_KIND, self.denoiser)
