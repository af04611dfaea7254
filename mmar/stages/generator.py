"""Stage 2: training MAN (with SAC) to predict the frozen tokenizer's token pyramid (DESIGN.md §7).

Each training window is tokenised on the fly by the frozen tokenizer; MAN sees the trackers and,
by teacher forcing, the cumulative ``f_hat`` of the coarser scales, and predicts every scale's
tokens, in float32 outside any autocast as the release extracts them. The release leaves its
tokenizer in train mode for this but builds it with dropout 0 (``--vqvae_dropout 0.0`` in its VAR
files' args), which is the eval mode used here: the tokens are the ones the tokenizer decodes.

Loss: cross-entropy per position, no label smoothing, weighted by ``loss.scale_weighting``:
``"positions"`` (the release) averages over all ``L`` positions, so scales weigh 5:10:20;
``"scales"`` averages the per-scale means. The continuous ablation (``continuous_ae``) regresses the
latents with a squared error per position, the same weighting applied: the tokenizer's latents are
what its own VQ loss measures with a squared error, and MSE is the Gaussian counterpart of the CE.

Optimisation (the release): AdamW, betas (0.9, 0.95), weight decay 0.05 except on
``man.no_weight_decay()``; learning rate stepped per optimizer step by :class:`WarmupHoldDecay`
(VAR's ``lin0``). Gradient clipping (2.0) is the Trainer's ``gradient_clip_val``, set by the
pipeline. Validation: teacher-forced CE/accuracy on the non-overlapping windows of every sequence,
and the generated motion of the first ``val_sequences`` sequences through the online protocol,
scored with every published metric (``val/mpjpe``, ...).

The tokenizer is a frozen submodule (so it follows the module's device) but no part of the
checkpoint: it is reloaded from ``tokenizer_path`` and its weights are put back into a checkpoint
being loaded, which keeps resuming and ``load_from_checkpoint`` strict.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor

from mmar.eval.evaluate import Evaluator
from mmar.eval.metrics import metric_collection
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.tokenizer import TokenizerConfig
from mmar.predictor import SHARED_FIELDS, Decoding, MotionMARPredictor, check_compatible
from mmar.stages.common import check_data, export_model, load_model, with_defaults
from mmar.stages.tokenizer import load_tokenizer
from mmar.utils import plain

KIND = "generator"
WEIGHTINGS = ("positions", "scales")
LOSS_DEFAULTS = {"scale_weighting": "positions"}
OPTIM_DEFAULTS = {
    "lr": 2.0e-4, "weight_decay": 0.05, "betas": [0.9, 0.95], "warmup_epochs": 10,
    "warmup_start": 0.005, "hold_fraction": 0.05, "final_factor": 0.1,
}  # fmt: skip
TOKENIZER_PREFIX = "tokenizer."
VAL_BATCH_WINDOWS = 1024


def man_config(model: dict, tokenizer: TokenizerConfig) -> MANConfig:
    """MANConfig from ``model``; the fields shared with the tokenizer default to the tokenizer's."""
    unknown = set(model) - {f.name for f in fields(MANConfig)}
    if unknown:
        raise ValueError(f"GeneratorStage: unknown model (MANConfig) fields {sorted(unknown)}")
    shared = {man_field: getattr(tokenizer, tok) for man_field, tok in SHARED_FIELDS.items()}
    config = MANConfig(**{**shared, **model})
    check_compatible(tokenizer, config)
    return config


def scale_means(per_position: Tensor, scales: tuple[int, ...]) -> list[Tensor]:
    """The mean of ``per_position [B, L]`` over each scale's positions."""
    return [chunk.mean() for chunk in per_position.split(scales, dim=1)]


def per_scale(name: str, per_position: Tensor, scales: tuple[int, ...]) -> dict[str, Tensor]:
    """``{"<name>/<t_k>": mean over scale k}``: the logged per-scale terms."""
    means = scale_means(per_position, scales)
    return {f"{name}/{t}": mean for t, mean in zip(scales, means, strict=True)}


def weigh_scales(per_position: Tensor, scales: tuple[int, ...], weighting: str) -> Tensor:
    """``"positions"``: the mean over all ``L`` positions; ``"scales"``: the mean of scale means."""
    if weighting == "positions":
        return per_position.mean()
    if weighting == "scales":
        return torch.stack(scale_means(per_position, scales)).mean()
    raise ValueError(f"scale_weighting must be one of {WEIGHTINGS}, got {weighting!r}")


@dataclass
class WarmupHoldDecay:
    """Learning-rate factor per optimizer step (VAR's ``lin0``; DESIGN.md §7).

    Linear from ``warmup_start`` to 1 over ``warmup_steps``, then 1 for ``hold_fraction`` of the
    remaining steps, then linear down to ``final_factor`` at the last step, ``total_steps - 1``.
    A callable object rather than a closure: LambdaLR checkpoints its fields.
    """

    total_steps: int
    warmup_steps: int
    warmup_start: float = 0.005
    hold_fraction: float = 0.05
    final_factor: float = 0.1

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


class GeneratorStage(L.LightningModule):
    def __init__(
        self,
        model: dict,
        loss: dict,
        optim: dict,
        data: dict,
        decoding: dict,
        tokenizer_path: str,
        val_sequences: int = 4,
    ):
        super().__init__()
        model, loss, optim, data, decoding = map(plain, (model, loss, optim, data, decoding))
        skeleton = check_data("GeneratorStage", data)
        self.loss_config = with_defaults("GeneratorStage", "loss", dict(loss), LOSS_DEFAULTS)
        if self.loss_config["scale_weighting"] not in WEIGHTINGS:
            raise ValueError(
                f"GeneratorStage: loss.scale_weighting must be one of {WEIGHTINGS}, "
                f"got {self.loss_config['scale_weighting']!r}"
            )
        self.optim_config = with_defaults("GeneratorStage", "optim", dict(optim), OPTIM_DEFAULTS)
        if val_sequences < 0:
            raise ValueError(f"GeneratorStage: val_sequences must be >= 0, got {val_sequences}")
        self.save_hyperparameters({
            "model": model, "loss": loss, "optim": optim, "data": data, "decoding": decoding,
            "tokenizer_path": str(tokenizer_path), "val_sequences": val_sequences,
        })  # fmt: skip

        self.tokenizer = load_tokenizer(tokenizer_path)
        tok = self.tokenizer.config
        tracked = list(data["tracked_joints"])
        if (tok.tracker_joints, tok.window) != (len(tracked), int(data["window"])):
            raise ValueError(
                f"GeneratorStage: the tokenizer {tokenizer_path} takes {tok.tracker_joints} "
                f"trackers and {tok.window}-frame windows; the data has tracked joints "
                f"{tracked} and window {data['window']}"
            )
        self.man = MotionAutoregressiveNetwork(man_config(dict(model), tok))
        self.val_sequences = val_sequences
        self.window = tok.window
        # A plain attribute, not a submodule: the predictor wraps the live MAN and tokenizer.
        self.evaluator = Evaluator(
            MotionMARPredictor(self.tokenizer, self.man, Decoding.of(decoding)),
            window=self.window, batch_windows=VAL_BATCH_WINDOWS, fps=data["fps"],
            skeleton=skeleton,
        )  # fmt: skip
        self.val_metrics = metric_collection(fps=data["fps"], prefix="val/")

    def train(self, mode: bool = True) -> GeneratorStage:
        super().train(mode)
        self.tokenizer.eval()  # frozen: its tokens are the targets and must not change
        return self

    # --- teacher forcing ---------------------------------------------------------------------

    def forward_windows(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The weighted loss of a batch of windows and its per-scale terms."""
        scales = self.man.config.scales
        # The targets in float32 outside any autocast (as released), in eval mode (see train()).
        with torch.no_grad(), torch.autocast(self.device.type, enabled=False):
            indices = self.tokenizer.encode(batch["targets"].float())
            inputs = self.man.teacher_inputs(self.tokenizer.quantizer, indices)
        outputs = self.man(batch["trackers"], inputs).float()
        target = torch.cat(indices, dim=1)
        if self.man.config.continuous:
            per_position = (outputs - target.float()).square().mean(dim=-1)
            terms = per_scale("mse", per_position, scales)
        else:
            per_position = F.cross_entropy(outputs.transpose(1, 2), target, reduction="none")
            correct = (outputs.argmax(dim=-1) == target).float()
            terms = {**per_scale("ce", per_position, scales), **per_scale("acc", correct, scales)}
            terms["acc"] = correct.mean()
        loss = weigh_scales(per_position, scales, self.loss_config["scale_weighting"])
        return loss, terms

    def _log_terms(self, split: str, loss: Tensor, terms: dict[str, Tensor], size: int) -> None:
        self.log(f"{split}/loss", loss, batch_size=size, prog_bar=True)
        self.log_dict({f"{split}/{k}": v for k, v in terms.items()}, batch_size=size)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        loss, terms = self.forward_windows(batch)
        self._log_terms("train", loss, terms, len(batch["targets"]))
        return loss

    def configure_optimizers(self):
        o = self.optim_config
        exempt = self.man.no_weight_decay()
        params = dict(self.man.named_parameters())
        groups = [
            {"params": [p for n, p in params.items() if n not in exempt], "weight_decay": o["weight_decay"]},
            {"params": [p for n, p in params.items() if n in exempt], "weight_decay": 0.0},
        ]  # fmt: skip
        optimizer = torch.optim.AdamW(groups, lr=o["lr"], betas=tuple(o["betas"]))
        total = self.trainer.estimated_stepping_batches
        epochs = self.trainer.max_epochs
        if not (total < float("inf") and epochs and epochs > 0):
            raise ValueError(
                "GeneratorStage: the learning-rate schedule needs a Trainer with max_epochs set "
                f"(got max_epochs={epochs}, {total} steps)"
            )
        schedule = WarmupHoldDecay(
            total_steps=int(total),
            warmup_steps=round(o["warmup_epochs"] * total / epochs),
            warmup_start=o["warmup_start"],
            hold_fraction=o["hold_fraction"],
            final_factor=o["final_factor"],
        )
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step"},
        }

    # --- validation: whole sequences ---------------------------------------------------------

    @property
    def predictor(self) -> MotionMARPredictor:
        """The live MAN and the tokenizer as an online-protocol predictor (run it in eval mode)."""
        return self.evaluator.predictor

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        targets, trackers = batch["targets"][0], batch["trackers"][0]
        count = len(targets) // self.window
        if count:
            windows = {
                key: x[: count * self.window].unflatten(0, (count, self.window))
                for key, x in (("targets", targets), ("trackers", trackers))
            }
            self._log_terms("val", *self.forward_windows(windows), count)
        if batch_idx < self.val_sequences:  # generated motion, the online protocol
            self.evaluator.update(self.val_metrics, batch)

    def on_validation_epoch_end(self) -> None:
        if self.val_sequences:
            self.log_dict({k: v.float() for k, v in self.val_metrics.compute().items()})
        self.val_metrics.reset()

    # --- checkpoints: the tokenizer stays out ------------------------------------------------

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint["state_dict"]
        for key in [k for k in state if k.startswith(TOKENIZER_PREFIX)]:
            del state[key]

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        frozen = self.tokenizer.state_dict(prefix=TOKENIZER_PREFIX)
        checkpoint["state_dict"].update(frozen)

    # --- the stage's product -----------------------------------------------------------------

    def export(self) -> dict:
        """What the pipeline saves as the stage's ``model.pt`` (MAN only; not the tokenizer)."""
        return export_model(KIND, self.man)


def load_generator(path: str | Path) -> MotionAutoregressiveNetwork:
    """The frozen MAN (eval mode, no gradients) of a ``model.pt`` written from :meth:`export`."""
    return load_model(path, KIND, MANConfig, MotionAutoregressiveNetwork)


def load_predictor(
    tokenizer_path: str | Path,
    generator_path: str | Path,
    decoding: dict | Decoding | None = None,
    seed: int | None = None,
) -> MotionMARPredictor:
    """The MotionMAR predictor of two trained stages' model files (both frozen)."""
    return MotionMARPredictor(
        load_tokenizer(tokenizer_path), load_generator(generator_path), decoding, seed
    )
