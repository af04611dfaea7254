"""Stage 1: training the TMT VQ-VAE (docs/model.md) on random 20-frame windows.

Loss = ``rec`` x 6D reconstruction (the root weighted by ``root_weight``) + ``velocity`` x 6D
velocity + ``local_joints`` x root-relative FK joints + ``hands`` x wrists of the head-aligned
prediction against the wrist trackers + ``vq`` x the quantiser's loss (+ ``levels`` x the per-level
reconstructions of the spatial hierarchy, ``model.hierarchy: spatial``). The defaults are the
release's; the paper states ``rec 1, vq 0.25, local_joints 5, hands 5`` with no velocity term and an
unweighted root (``velocity: 0, root_weight: 1``). A term whose weight is 0 is not computed.

Validation reconstructs whole sequences from consecutive non-overlapping windows (the offline
protocol, docs/conventions.md) and scores them with every published metric (``val/mpjpe``, ...), the body
placed by FK of the prediction with its head on the head tracker.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from torch import Tensor

from mmar import losses
from mmar.body import GROUPS
from mmar.layout import HEAD
from mmar.models.checkpoint import model_classes
from mmar.models.dropout import MASKS
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig
from mmar.stages.base import DatasetInfo, Stage
from mmar.stages.config import AdamW, Fit, LossWeights, MultiStep

SPATIAL_OWN = ("scales", "levels")  # the spatial hierarchy's defaults differ from the temporal's


@dataclass
class TokenizerLoss(LossWeights):
    rec: float = 1.0
    root_weight: float = 0.2  # inside rec
    velocity: float = 10.0
    local_joints: float = 5.0
    hands: float = 5.0
    vq: float = 0.25
    levels: float = 1.0  # the spatial hierarchy's per-level reconstructions

    OPTIONS = ("root_weight", "levels")


@dataclass
class TokenizerSection:
    """``tokenizer:`` (the release's S1 setting)."""

    _target_: str = "mmar.stages.tokenizer.TokenizerStage"
    model: TokenizerConfig = field(default_factory=TokenizerConfig)
    loss: TokenizerLoss = field(default_factory=TokenizerLoss)
    optim: AdamW = field(default_factory=lambda: AdamW(lr=1.0e-4, betas=(0.9, 0.99)))
    schedule: MultiStep = field(default_factory=lambda: MultiStep(milestones=[30, 50], gamma=0.25))
    # the release trains the VQ-VAE in float32 whatever the trainer
    fit: Fit = field(default_factory=lambda: Fit(epochs=60, precision="32-true"))

    @staticmethod
    def training_revision(section: dict) -> str | None:
        """What the stage key hashes beyond the section: the dropout masks' draw where the model
        drops anything (:mod:`mmar.models.dropout`; keys of dropout-free tokenizers, every shipped
        record's, stay as they were)."""
        return MASKS if section["model"].get("dropout") else None


class Reconstruction:
    """The tokenizer as a protocol predictor: each window of targets encoded and decoded with its
    trackers (``uses_targets`` makes the protocol hand over the target windows)."""

    uses_targets = True

    def __init__(self, model: MotionTokenizer):
        self.model = model

    def __call__(self, trackers: Tensor, targets: Tensor) -> Tensor:
        return self.model(targets, trackers).recon


class TokenizerStage(Stage):
    Config = TokenizerSection

    def __init__(self, config: dict | None, dataset: DatasetInfo | dict):
        super().__init__(config, dataset)
        model = self.config["model"]
        self.loss_weights = TokenizerLoss(**self.config["loss"])
        hierarchy = model["hierarchy"]
        config_cls, model_cls = model_classes("tokenizer", hierarchy)
        if hierarchy != "temporal":  # its own scales and levels unless given (not the temporal's)
            given = (config or {}).get("model", {})
            model = {k: v for k, v in model.items() if k in given or k not in SPATIAL_OWN}
        tokenizer = config_cls(**model)
        self.check_sizes(tokenizer)
        # a layout without the head or a wrist fails here rather than at the first step
        losses.tracker_rows(self.tracked_joints, (HEAD, *GROUPS["hands"]))
        self.model = model_cls(tokenizer)
        self.validate_with(Reconstruction(self.model), protocol="offline")

    # --- training ----------------------------------------------------------------------------

    def loss_terms(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """The unweighted terms with a non-zero weight, and the quantiser's statistics."""
        w = self.loss_weights
        out = self.model(batch["targets"], batch["trackers"])
        terms = losses.body_terms(out.recon, batch, asdict(w), self.skeleton, self.tracked_joints)
        if w.vq:
            terms["vq"] = out.vq_loss
        if w.levels and out.level_loss is not None:
            terms["levels"] = out.level_loss
        return terms, out.stats

    def weighted(self, terms: dict[str, Tensor]) -> Tensor:
        return sum(getattr(self.loss_weights, name) * term for name, term in terms.items())

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        terms, stats = self.loss_terms(batch)
        total = self.weighted(terms)
        size = len(batch["targets"])
        self.log("train/loss", total, batch_size=size, prog_bar=True)
        self.log_dict({f"train/{k}": v for k, v in terms.items()}, batch_size=size)
        self.log_dict({f"train/{k}": v for k, v in stats.items()}, batch_size=size)
        return total

    # --- validation: whole sequences ---------------------------------------------------------

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self.evaluator.update(self.val_metrics, batch)
