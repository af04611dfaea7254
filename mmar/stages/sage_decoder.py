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

import torch
from torch import Tensor

from mmar.eval.evaluate import Evaluator
from mmar.eval.metrics import metric_collection
from mmar.models.sage import (
    FullBodyDecoder,
    FullBodyDecoderConfig,
    SagePredictor,
    sample_latents,
)
from mmar.stages.common import check_data, export_model, with_defaults
from mmar.stages.sage import (
    BODY_LOSS_DEFAULTS,
    DECODER_KIND,
    OPTIM_DEFAULTS,
    FrozenUpstream,
    adamw_multistep,
    body_loss_terms,
    check_weights,
    data_sizes,
    load_denoiser,
    load_tokenizers,
    model_config,
    sequence_windows,
)
from mmar.utils import plain

LATENTS = ("sampled", "encoded")
TERMS = ("rec", "velocity", "local_joints", "hands")
VAL_SEED = 0
VAL_BATCH_WINDOWS = 1024


class SageDecoderStage(FrozenUpstream):
    def __init__(
        self,
        model: dict,
        loss: dict,
        optim: dict,
        data: dict,
        sage_vqvae_path: str,
        sage_upper_path: str,
        sage_lower_path: str,
        latents: str = "sampled",
        sample_steps: int = 5,
        val_sequences: int = 4,
    ):
        super().__init__()
        model, loss, optim, data = (dict(plain(x)) for x in (model, loss, optim, data))
        skeleton = check_data("SageDecoderStage", data)
        self.loss_weights = with_defaults("SageDecoderStage", "loss", loss, BODY_LOSS_DEFAULTS)
        check_weights("SageDecoderStage", self.loss_weights, TERMS)
        self.optim_config = with_defaults("SageDecoderStage", "optim", optim, OPTIM_DEFAULTS)
        if latents not in LATENTS:
            raise ValueError(f"SageDecoderStage: latents must be one of {LATENTS}, got {latents!r}")
        if val_sequences < 0:
            raise ValueError(f"SageDecoderStage: val_sequences must be >= 0, got {val_sequences}")
        self.save_hyperparameters({
            "model": model, "loss": loss, "optim": optim, "data": data,
            "sage_vqvae_path": str(sage_vqvae_path), "sage_upper_path": str(sage_upper_path),
            "sage_lower_path": str(sage_lower_path), "latents": latents,
            "sample_steps": sample_steps, "val_sequences": val_sequences,
        })  # fmt: skip

        self.upper, self.lower = load_denoiser(sage_upper_path), load_denoiser(sage_lower_path)
        self.frozen = ("upper", "lower")
        if latents == "encoded":
            self.tokenizers = load_tokenizers(sage_vqvae_path)
            self.frozen = ("upper", "lower", "tokenizers")
        given = {
            **data_sizes(data), "tracker_dim": self.upper.config.tracker_dim,
            "latent_dim": self.upper.config.latent_dim,
        }  # fmt: skip
        config = model_config("SageDecoderStage", FullBodyDecoderConfig, model, given)
        self.decoder = FullBodyDecoder(config)
        self.latent_source, self.val_sequences, self.window = latents, val_sequences, config.window
        self.tracked_joints = tuple(int(j) for j in data["tracked_joints"])
        self.skeleton = skeleton
        self.sample_steps = sample_steps
        # A plain attribute, not a submodule: the predictor wraps the live decoder.
        self.evaluator = Evaluator(
            SagePredictor(self.upper, self.lower, self.decoder, sample_steps, seed=VAL_SEED),
            window=self.window, batch_windows=VAL_BATCH_WINDOWS, fps=data["fps"],
            skeleton=skeleton,
        )  # fmt: skip
        self.val_metrics = metric_collection(fps=data["fps"], prefix="val/")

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
        terms = body_loss_terms(pred, batch, self.loss_weights, self.skeleton, self.tracked_joints)
        total = sum(self.loss_weights[name] * term for name, term in terms.items())
        size = len(pred)
        self.log(f"{split}/loss", total, batch_size=size, prog_bar=True)
        self.log_dict({f"{split}/loss/{k}": v for k, v in terms.items()}, batch_size=size)
        return total

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        return self._loss("train", batch)

    def configure_optimizers(self):
        return adamw_multistep(self.decoder.parameters(), self.optim_config)

    # --- validation: whole sequences ---------------------------------------------------------

    def on_validation_epoch_start(self) -> None:
        self.evaluator.predictor.reseed()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        windows = sequence_windows(batch, self.window, ("targets", "trackers", "positions"))
        if len(windows["targets"]):
            self._loss("val", windows)
        if batch_idx < self.val_sequences:
            self.evaluator.update(self.val_metrics, batch)

    def on_validation_epoch_end(self) -> None:
        if self.val_sequences:
            self.log_dict({k: v.float() for k, v in self.val_metrics.compute().items()})
        self.val_metrics.reset()

    # --- the stage's product -----------------------------------------------------------------

    def export(self) -> dict:
        """What the pipeline saves as the stage's ``model.pt`` (the decoder only)."""
        return export_model(DECODER_KIND, self.decoder)
