"""Stage 3: training the MRN on the frozen MotionMAR predictor's decoded motion (DESIGN.md §7).

Inputs. The release generates the MRN's inputs anew every epoch: a random 500-frame clip of each
training sequence, every one of its 481 sliding 20-frame windows (no front padding) through the
frozen MAN and decoder with the test decoding settings, each window's last frame kept. Here the
frozen predictor runs **once** over every whole training and validation sequence (the online
protocol, :func:`~mmar.eval.protocol.online_predict`), the results are cached as float32 arrays,
and each epoch draws its random clips from the cache: the frames at or after ``window - 1`` of a
training sequence are exactly the predictions of its unpadded windows. With deterministic decoding
(argmax or soft, the released setting) this equals regenerating every epoch; with sampling it
fixes one sample per frame instead of drawing a new one each epoch.

Loss = ``rec`` x SmoothL1 on 6D + ``rotation`` x the axis-angle wrap L1 (``rotation_distance:
geodesic``: the SO(3) angle, the ``geodesic_loss`` ablation) + ``velocity`` / ``velocity3`` x the
6D velocity at stride 1 / 3 (frame pairs (3k+3, 3k)) + ``local_joints`` x the mean distance of
root-relative FK joints + ``hands`` x joints 15, 20, 21 of both bodies placed on the head tracker
+ ``jitter`` x the third differences of the prediction's root-relative joints. Defaults: the
release's S1 weights (``conf/experiment/paper_s2`` has S2/S3's; ``recipe=paper`` only the terms the
paper states, weight 1 each, with its L1 velocity distance). A term whose weight is 0 is not computed;
the terms run in float32 even under mixed precision (third differences of positions are far below
fp16's resolution).

:class:`BaseRefinerStage` is this training on any predictor's cached output; SAGE's refiner
(:mod:`mmar.stages.sage_refiner`) is one.

Logged: ``train/loss``, ``val/loss`` and each term as ``{train,val}/loss/<term>``. Validation
refines each whole validation sequence's cached online prediction and logs every published metric
(``val/mpjpe``, ...) beside the unrefined ``val/unrefined/{mpjpe,mpjve,jitter}``.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import lightning as L
import torch
from torch import Tensor
from torchmetrics import MetricCollection

from mmar import losses
from mmar.body import NUM_JOINTS
from mmar.body.rotations import sixd_to_rotmat
from mmar.data.store import MotionStore
from mmar.eval.evaluate import Evaluator
from mmar.eval.metrics import SequenceMetric, metric_collection
from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.predictor import Decoding
from mmar.stages.common import check_data, export_model, load_model, with_defaults
from mmar.stages.refiner_data import (
    MIN_FRAMES,
    GeneratedInputs,
    PredictedInputs,
    RefinerDataModule,
)
from mmar.utils import plain

KIND = "refiner"
LOSS_DEFAULTS = {
    "rec": 0.14, "rotation": 0.14, "velocity": 48.0, "velocity3": 16.0, "local_joints": 0.14,
    "hands": 0.1, "jitter": 0.24, "rotation_distance": "wrap", "velocity_distance": "smooth_l1",
}  # fmt: skip
OPTIM_DEFAULTS = {
    "lr": 8.0e-5, "weight_decay": 1.0e-4, "betas": [0.9, 0.999], "milestones": [15], "gamma": 0.2,
}  # fmt: skip
ROTATION_DISTANCES = {"wrap": losses.wrapped_rotation, "geodesic": losses.geodesic_rotation}
VELOCITY_DISTANCES = {"smooth_l1": losses.velocity, "l1": losses.velocity_l1}
UNREFINED_METRICS = ("mpjpe", "mpjve", "jitter")
FRAMES_NEEDED = {"velocity": 2, "velocity3": 4, "jitter": MIN_FRAMES}  # refined frames per term


def _check_loss(config: dict) -> None:
    for key, choices in (
        ("rotation_distance", ROTATION_DISTANCES),
        ("velocity_distance", VELOCITY_DISTANCES),
    ):
        if config[key] not in choices:
            raise ValueError(
                f"RefinerStage: loss.{key} must be one of {list(choices)}, got {config[key]!r}"
            )
    negative = {k: v for k, v in config.items() if not isinstance(v, str) and v < 0}
    if negative:
        raise ValueError(f"RefinerStage: loss weights must be >= 0, got {negative}")


class BaseRefinerStage(L.LightningModule):
    """The MRN's training without its inputs: a subclass saves its hyperparameters and sets
    ``self.inputs``, the :class:`~mmar.stages.refiner_data.PredictedInputs` of its predictor."""

    inputs: PredictedInputs

    def __init__(self, model: dict, loss: dict, optim: dict, data: dict, clip_frames: int):
        super().__init__()
        model, loss, optim, data = map(plain, (model, loss, optim, data))
        name = type(self).__name__
        skeleton = check_data(name, data)
        self.loss_config = with_defaults(name, "loss", dict(loss), LOSS_DEFAULTS)
        _check_loss(self.loss_config)
        self.optim_config = with_defaults(name, "optim", dict(optim), OPTIM_DEFAULTS)
        self.window = int(data["window"])
        if clip_frames < self.window + MIN_FRAMES - 1:
            raise ValueError(
                f"{name}: clip_frames={clip_frames} leaves fewer than {MIN_FRAMES} refined "
                f"frames after the first {self.window}-frame window"
            )
        unknown = set(model) - {f.name for f in fields(RefinerConfig)}
        if unknown:
            raise ValueError(f"{name}: unknown model (RefinerConfig) fields {sorted(unknown)}")

        self.model = MotionRefiner(RefinerConfig(**{"num_joints": NUM_JOINTS, **model}))
        self.clip_frames = clip_frames
        self.tracked_joints = tuple(int(j) for j in data["tracked_joints"])
        (self.head_row,) = losses.tracker_rows(self.tracked_joints, (losses.HEAD,))
        self.skeleton = skeleton
        # The predictions come from the cache: the Evaluator only poses and scores them.
        self.evaluator = Evaluator(
            None, window=self.window, fps=data["fps"], skeleton=self.skeleton
        )
        self.val_metrics = metric_collection(fps=data["fps"], prefix="val/")
        self.unrefined_metrics = MetricCollection(
            {name: SequenceMetric(name, fps=data["fps"]) for name in UNREFINED_METRICS},
            prefix="val/unrefined/",
            compute_groups=False,
        )

    def datamodule(self, store: str | MotionStore, **options) -> RefinerDataModule:
        """The stage's data: ``store`` through this stage's generated-input cache.

        ``options`` are :class:`~mmar.data.datamodule.MotionDataModule`'s (``batch_size`` (1, the
        release's), ``val_fraction``, ``val_on_test``, ``max_val_sequences``, ``num_workers``, ...).
        """
        return RefinerDataModule(store, self.inputs, self.clip_frames, **options)

    def forward(self, pred6d: Tensor) -> Tensor:
        return self.model(pred6d)

    # --- losses ------------------------------------------------------------------------------

    def loss_terms(self, refined: Tensor, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The unweighted terms with a non-zero weight, of ``refined [B, T, 22, 6]``.

        A clip too short for a term (a sequence of 20 to 22 frames refines 1 to 3 frames; the
        stride-1/3 velocities need 2/4, the jitter 4) leaves that term out.
        """
        short = {term for term, needed in FRAMES_NEEDED.items() if refined.shape[1] < needed}
        w = {key: 0 if key in short else value for key, value in self.loss_config.items()}
        targets = batch["targets"].float()
        with torch.autocast(refined.device.type, enabled=False):
            refined = refined.float()
            terms = {}
            if w["rec"]:
                terms["rec"] = losses.smooth_l1(refined, targets)
            if w["rotation"]:
                terms["rotation"] = ROTATION_DISTANCES[w["rotation_distance"]](refined, targets)
            velocity = VELOCITY_DISTANCES[w["velocity_distance"]]
            for name, stride in (("velocity", 1), ("velocity3", 3)):
                if w[name]:
                    terms[name] = velocity(refined, targets, stride)
            if w["local_joints"] or w["hands"] or w["jitter"]:
                positions = losses.fk_positions(sixd_to_rotmat(refined), self.skeleton)
                gt_positions = batch["positions"].float()
            if w["local_joints"]:
                terms["local_joints"] = losses.joint_distance(positions, gt_positions)
            if w["hands"]:
                head = batch["trackers"][..., self.head_row, losses.POSITION].float()
                terms["hands"] = losses.head_aligned_joints(positions, gt_positions, head)
            if w["jitter"]:
                terms["jitter"] = losses.jitter(positions)
        return terms

    def _loss(self, split: str, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The refined motion and its weighted loss, every term logged under ``split/``."""
        refined = self.model(batch["pred6d"])
        terms = self.loss_terms(refined, batch)
        total = sum(self.loss_config[name] * term for name, term in terms.items())
        size = len(refined)
        self.log(f"{split}/loss", total, batch_size=size, prog_bar=True)
        # under loss/: the jitter term would otherwise collide with the Jitter metric
        self.log_dict({f"{split}/loss/{k}": v for k, v in terms.items()}, batch_size=size)
        return refined, total

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        return self._loss("train", batch)[1]

    def configure_optimizers(self):
        o = self.optim_config
        optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=o["lr"], weight_decay=o["weight_decay"],
            betas=tuple(o["betas"]),
        )  # fmt: skip
        scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, o["milestones"], o["gamma"])
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"},
        }

    # --- validation: whole sequences, their cached online prediction --------------------------

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        refined, _ = self._loss("val", batch)
        self.evaluator.update(self.val_metrics, batch, pred6d=refined)
        self.evaluator.update(self.unrefined_metrics, batch, pred6d=batch["pred6d"])

    def on_validation_epoch_end(self) -> None:
        for metrics in (self.val_metrics, self.unrefined_metrics):
            self.log_dict({k: v.float() for k, v in metrics.compute().items()})
            metrics.reset()

    # --- the stage's product -----------------------------------------------------------------

    def export(self) -> dict:
        """What the pipeline saves as the stage's ``model.pt``."""
        return export_model(KIND, self.model)


class RefinerStage(BaseRefinerStage):
    """The MRN on the frozen MotionMAR predictor (tokenizer + MAN, ``decoding``)."""

    def __init__(
        self,
        model: dict,
        loss: dict,
        optim: dict,
        data: dict,
        tokenizer_path: str,
        generator_path: str,
        decoding: dict,
        clip_frames: int = 500,
        cache_dir: str | None = None,
    ):
        model, loss, optim, data, decoding = map(plain, (model, loss, optim, data, decoding))
        super().__init__(model, loss, optim, data, clip_frames)
        self.save_hyperparameters({
            "model": model, "loss": loss, "optim": optim, "data": data, "decoding": decoding,
            "tokenizer_path": str(tokenizer_path), "generator_path": str(generator_path),
            "clip_frames": clip_frames, "cache_dir": None if cache_dir is None else str(cache_dir),
        })  # fmt: skip
        self.inputs = GeneratedInputs(
            tokenizer_path, generator_path, Decoding.of(decoding), self.window, cache_dir
        )


def load_refiner(path: str | Path) -> MotionRefiner:
    """The frozen MRN (eval mode, no gradients) of a ``model.pt`` written from :meth:`export`.

    It is the Evaluator's ``refiner`` as it is: ``refiner(pred6d [1, T, 22, 6]) -> [1, T, 22, 6]``.
    """
    return load_model(path, KIND, RefinerConfig, MotionRefiner)
