"""Stage 1: training the TMT VQ-VAE (DESIGN.md §7) on random 20-frame windows.

Loss = ``rec`` x 6D reconstruction (the root weighted by ``root_weight``) + ``velocity`` x 6D
velocity + ``local_joints`` x root-relative FK joints + ``hands`` x wrists of the head-aligned
prediction against the wrist trackers + ``vq`` x the quantiser's loss (+ ``levels`` x the per-level
reconstructions of the spatial hierarchy, ``model.hierarchy: spatial``). The defaults are the
release's; the paper states ``rec 1, vq 0.25, local_joints 5, hands 5`` with no velocity term and an
unweighted root (``velocity: 0, root_weight: 1``). A term whose weight is 0 is not computed.

Validation reconstructs whole sequences from consecutive non-overlapping windows (the offline
protocol, DESIGN.md §6) and scores them with every published metric (``val/mpjpe``, ...), the body
placed by FK of the prediction with its head on the head tracker.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch
from torch import Tensor

from mmar import losses
from mmar.body import GROUPS
from mmar.body.rotations import sixd_to_rotmat
from mmar.eval.evaluate import Evaluator
from mmar.eval.metrics import metric_collection
from mmar.models import MotionTokenizer, TokenizerConfig
from mmar.models.spatial import SpatialTokenizer, SpatialTokenizerConfig
from mmar.stages.common import check_data, export_model, load_model, with_defaults
from mmar.utils import plain

KIND = "tokenizer"
LOSS_DEFAULTS = {
    "rec": 1.0, "root_weight": 0.2, "velocity": 10.0, "local_joints": 5.0, "hands": 5.0, "vq": 0.25,
    "levels": 1.0,
}  # fmt: skip
OPTIM_DEFAULTS = {
    "lr": 1.0e-4, "weight_decay": 1.0e-4, "betas": [0.9, 0.99], "milestones": [30, 50], "gamma": 0.25,
}  # fmt: skip
TERMS = ("rec", "velocity", "local_joints", "hands", "vq")  # root_weight is inside rec
# model.hierarchy -> the tokenizer's config and model classes
HIERARCHIES = {
    "temporal": (TokenizerConfig, MotionTokenizer),
    "spatial": (SpatialTokenizerConfig, SpatialTokenizer),
}


def tokenizer_classes(hierarchy: str) -> tuple[type[TokenizerConfig], type[MotionTokenizer]]:
    if hierarchy not in HIERARCHIES:
        raise ValueError(
            f"tokenizer model.hierarchy must be one of {list(HIERARCHIES)}, got {hierarchy!r}"
        )
    return HIERARCHIES[hierarchy]


class Reconstruction:
    """The tokenizer as a protocol predictor: each window of targets encoded and decoded with its
    trackers (``uses_targets`` makes the protocol hand over the target windows)."""

    uses_targets = True

    def __init__(self, model: MotionTokenizer):
        self.model = model

    def __call__(self, trackers: Tensor, targets: Tensor) -> Tensor:
        return self.model(targets, trackers).recon


class TokenizerStage(L.LightningModule):
    def __init__(self, model: dict, loss: dict, optim: dict, data: dict):
        super().__init__()
        model, loss, optim, data = (dict(plain(x)) for x in (model, loss, optim, data))
        skeleton = check_data("TokenizerStage", data)
        self.loss_weights = with_defaults("TokenizerStage", "loss", loss, LOSS_DEFAULTS)
        self.optim_config = with_defaults("TokenizerStage", "optim", optim, OPTIM_DEFAULTS)
        if any(v < 0 for v in self.loss_weights.values()):
            raise ValueError(f"TokenizerStage: loss weights must be >= 0, got {self.loss_weights}")
        if not any(self.loss_weights[term] for term in TERMS):
            raise ValueError(f"TokenizerStage: every loss term has weight 0: {self.loss_weights}")
        self.save_hyperparameters({"model": model, "loss": loss, "optim": optim, "data": data})

        self.tracked_joints = tuple(int(j) for j in data["tracked_joints"])
        self.skeleton = skeleton
        self.window = int(data["window"])
        given = {"tracker_joints": len(self.tracked_joints), "window": self.window}
        config_cls, model_cls = tokenizer_classes(model.get("hierarchy", "temporal"))
        config = config_cls(**{**given, **model})
        for key, value in given.items():
            if getattr(config, key) != value:
                raise ValueError(
                    f"TokenizerStage: model.{key}={getattr(config, key)} but the data has {value}"
                )
        # a layout without the head or a wrist fails here rather than at the first step
        losses.tracker_rows(self.tracked_joints, (losses.HEAD, *GROUPS["hands"]))
        self.model = model_cls(config)
        self.val_metrics = metric_collection(fps=data["fps"], prefix="val/")
        self.evaluator = Evaluator(
            Reconstruction(self.model), protocol="offline", window=self.window, fps=data["fps"],
            skeleton=self.skeleton,
        )  # fmt: skip

    # --- training ----------------------------------------------------------------------------

    def loss_terms(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The unweighted terms with a non-zero weight, and the quantiser's statistics."""
        w = self.loss_weights
        out = self.model(batch["targets"], batch["trackers"])
        terms = {}
        if w["rec"]:
            terms["rec"] = losses.rotation_reconstruction(
                out.recon, batch["targets"], w["root_weight"]
            )
        if w["velocity"]:
            terms["velocity"] = losses.velocity(out.recon, batch["targets"])
        if w["local_joints"] or w["hands"]:
            # FK chains 22 products: in half precision the wrists would be off by millimetres.
            with torch.autocast(out.recon.device.type, enabled=False):
                rotmats = sixd_to_rotmat(out.recon.float())
                positions = losses.fk_positions(rotmats, self.skeleton)
            if w["local_joints"]:
                terms["local_joints"] = losses.local_joints(positions, batch["positions"])
            if w["hands"]:
                terms["hands"] = losses.hand_alignment(
                    rotmats, batch["trackers"], self.skeleton, self.tracked_joints, positions
                )
        if w["vq"]:
            terms["vq"] = out.vq_loss
        if w["levels"] and out.level_loss is not None:
            terms["levels"] = out.level_loss
        return terms, out.stats

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        terms, stats = self.loss_terms(batch)
        total = sum(self.loss_weights[name] * term for name, term in terms.items())
        size = len(batch["targets"])
        self.log("train/loss", total, batch_size=size, prog_bar=True)
        self.log_dict({f"train/{k}": v for k, v in terms.items()}, batch_size=size)
        self.log_dict({f"train/{k}": v for k, v in stats.items()}, batch_size=size)
        return total

    def configure_optimizers(self):
        o = self.optim_config
        optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=o["lr"], weight_decay=o["weight_decay"], betas=o["betas"]
        )
        scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, o["milestones"], o["gamma"])
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"},
        }

    # --- validation: whole sequences ---------------------------------------------------------

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self.evaluator.update(self.val_metrics, batch)

    def on_validation_epoch_end(self) -> None:
        self.log_dict({k: v.float() for k, v in self.val_metrics.compute().items()})
        self.val_metrics.reset()

    # --- the stage's product -----------------------------------------------------------------

    def export(self) -> dict:
        """What the pipeline saves as the stage's ``model.pt``."""
        return export_model(KIND, self.model)


def load_tokenizer(path: str | Path) -> MotionTokenizer:
    """The frozen tokenizer (eval mode, no gradients) of a ``model.pt`` written from :meth:`export`."""
    # Memory-mapped, reading the config's hierarchy does not read the weights.
    payload = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    config = payload.get("config") if isinstance(payload, dict) else None
    hierarchy = config.get("hierarchy", "temporal") if isinstance(config, dict) else "temporal"
    return load_model(path, KIND, *tokenizer_classes(hierarchy))
