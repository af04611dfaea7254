"""Stage 3: training the MRN on the frozen MotionMAR predictor's decoded motion (docs/model.md).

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
(:mod:`mmar.stages.sage.refiner`) is one. The upstream networks arrive frozen; the prediction is
cached in the stage's entry (``cache_dir``, :mod:`mmar.stages.predicted_inputs`).

Logged: ``train/loss``, ``val/loss`` and each term as ``{train,val}/loss/<term>``. Validation
refines each whole validation sequence's cached online prediction and logs every published metric
(``val/mpjpe``, ...) beside the unrefined ``val/unrefined/{mpjpe,mpjve,jitter}``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor
from torchmetrics import MetricCollection

from mmar import losses
from mmar.body import NUM_JOINTS
from mmar.body.rotations import sixd_to_rotmat
from mmar.data.store import MotionStore
from mmar.eval.metrics import SequenceMetric
from mmar.layout import HEAD, POSITION
from mmar.models.man import MotionAutoregressiveNetwork
from mmar.models.motionmar import Decoding, MotionMARPredictor
from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.models.tokenizer import MotionTokenizer
from mmar.stages.base import DatasetInfo, Stage
from mmar.stages.config import AdamW, Fit, LossWeights, MultiStep
from mmar.stages.predicted_inputs import PredictedInputs
from mmar.stages.refiner_data import MIN_FRAMES, RefinerDataModule

ROTATION_DISTANCES = {"wrap": losses.wrapped_rotation, "geodesic": losses.geodesic_rotation}
VELOCITY_DISTANCES = {"smooth_l1": losses.velocity, "l1": losses.velocity_l1}
UNREFINED_METRICS = ("mpjpe", "mpjve", "jitter")
FRAMES_NEEDED = {"velocity": 2, "velocity3": 4, "jitter": MIN_FRAMES}  # refined frames per term


@dataclass
class RefinerLoss(LossWeights):
    """The release's S1 weights (S2/S3: conf/model/motionmar/paper_s2.yaml)."""

    rec: float = 0.14
    rotation: float = 0.14
    velocity: float = 48.0
    velocity3: float = 16.0
    local_joints: float = 0.14
    hands: float = 0.1
    jitter: float = 0.24
    rotation_distance: str = "wrap"  # wrap: MotionMAR's axis-angle wrap L1; geodesic: SO(3) angle
    velocity_distance: str = "smooth_l1"

    OPTIONS = ("rotation_distance", "velocity_distance")

    def __post_init__(self) -> None:
        super().__post_init__()
        for key, choices in (
            ("rotation_distance", ROTATION_DISTANCES),
            ("velocity_distance", VELOCITY_DISTANCES),
        ):
            if getattr(self, key) not in choices:
                raise ValueError(
                    f"RefinerStage: loss.{key} must be one of {list(choices)}, "
                    f"got {getattr(self, key)!r}"
                )


def refiner_optim() -> AdamW:
    return AdamW(lr=8.0e-5)  # the paper says 1e-4


@dataclass
class RefinerSection:
    """``refiner:`` (the release's S1 setting)."""

    _target_: str = "mmar.stages.refiner.RefinerStage"
    model: RefinerConfig = field(default_factory=RefinerConfig)
    loss: RefinerLoss = field(default_factory=RefinerLoss)
    optim: AdamW = field(default_factory=refiner_optim)
    schedule: MultiStep = field(default_factory=lambda: MultiStep(milestones=[15], gamma=0.2))
    decoding: Any = field(default_factory=lambda: asdict(Decoding()))  # conf: ${eval.decoding}
    clip_frames: int = 500
    fit: Fit = field(
        default_factory=lambda: Fit(epochs=200, batch_size=1, val_every=10, log_every=50)
    )


class BaseRefinerStage(Stage):
    """The MRN's training without its inputs: a subclass sets ``self.inputs``, the
    :class:`~mmar.stages.predicted_inputs.PredictedInputs` of its predictor."""

    inputs: PredictedInputs

    def __init__(self, config: dict | None, dataset: DatasetInfo | dict):
        super().__init__(config, dataset)
        name = self.name()
        self.loss_config = RefinerLoss(**self.config["loss"])
        self.clip_frames = int(self.config["clip_frames"])
        if self.clip_frames < self.window + MIN_FRAMES - 1:
            raise ValueError(
                f"{name}: clip_frames={self.clip_frames} leaves fewer than {MIN_FRAMES} refined "
                f"frames after the first {self.window}-frame window"
            )
        self.model = MotionRefiner(
            RefinerConfig(**{"num_joints": NUM_JOINTS, **self.config["model"]})
        )
        (self.head_row,) = losses.tracker_rows(self.tracked_joints, (HEAD,))
        # The predictions come from the cache: the Evaluator only poses and scores them.
        fps = self.dataset.fps
        self.validate_with(None)
        self.unrefined_metrics = MetricCollection(
            {name: SequenceMetric(name, fps=fps) for name in UNREFINED_METRICS},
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
        c = self.loss_config
        w = {k: 0 if k in short else v for k, v in c.weights().items()}
        targets = batch["targets"].float()
        with torch.autocast(refined.device.type, enabled=False):
            refined = refined.float()
            terms = {}
            if w["rec"]:
                terms["rec"] = losses.smooth_l1(refined, targets)
            if w["rotation"]:
                terms["rotation"] = ROTATION_DISTANCES[c.rotation_distance](refined, targets)
            velocity = VELOCITY_DISTANCES[c.velocity_distance]
            for name, stride in (("velocity", 1), ("velocity3", 3)):
                if w[name]:
                    terms[name] = velocity(refined, targets, stride)
            if w["local_joints"] or w["hands"] or w["jitter"]:
                positions = losses.fk_positions(sixd_to_rotmat(refined), self.skeleton)
                gt_positions = batch["positions"].float()
            if w["local_joints"]:
                terms["local_joints"] = losses.joint_distance(positions, gt_positions)
            if w["hands"]:
                head = batch["trackers"][..., self.head_row, POSITION].float()
                terms["hands"] = losses.head_aligned_joints(positions, gt_positions, head)
            if w["jitter"]:
                terms["jitter"] = losses.jitter(positions)
        return terms

    def _loss(self, split: str, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The refined motion and its weighted loss, every term logged under ``split/``."""
        refined = self.model(batch["pred6d"])
        terms = self.loss_terms(refined, batch)
        total = sum(getattr(self.loss_config, name) * term for name, term in terms.items())
        # under loss/: the jitter term would otherwise collide with the Jitter metric
        self.log_terms(split, total, terms, len(refined))
        return refined, total

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        return self._loss("train", batch)[1]

    # --- validation: whole sequences, their cached online prediction --------------------------

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        refined, _ = self._loss("val", batch)
        self.evaluator.update(self.val_metrics, batch, pred6d=refined)
        self.evaluator.update(self.unrefined_metrics, batch, pred6d=batch["pred6d"])


class RefinerStage(BaseRefinerStage):
    """The MRN on the frozen MotionMAR predictor (tokenizer + MAN, ``decoding``)."""

    Config = RefinerSection

    def __init__(
        self,
        config: dict | None,
        dataset: DatasetInfo | dict,
        tokenizer: MotionTokenizer,
        generator: MotionAutoregressiveNetwork,
        cache_dir: str | None = None,
    ):
        super().__init__(config, dataset)
        self.check_sizes(tokenizer.config, "the tokenizer's config")
        decoding = Decoding(**self.config["decoding"])
        self.inputs = PredictedInputs(
            lambda: MotionMARPredictor(tokenizer, generator, decoding),
            {"tokenizer": tokenizer, "man": generator}, decoding.as_dict(), self.window, cache_dir,
        )  # fmt: skip
