"""What every trained stage shares: its config section, the data it is told about, frozen upstream
networks, the optimiser and schedule from config, and the logging of validation metrics.

A stage is ``Stage(config, dataset, **upstream)``: ``config`` its section (partial is fine: the
rest comes from the section dataclass ``Config``), ``dataset`` a :class:`DatasetInfo`, and each
upstream stage's trained network as a frozen module under that stage's name. Its product is the
network named by ``product`` (written by :func:`mmar.models.checkpoint.save_model`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import lightning as L
import torch
from hydra.utils import instantiate
from torch import Tensor, nn
from torchmetrics import MetricCollection

from mmar.body import Skeleton
from mmar.data.datamodule import RANK_WEIGHT
from mmar.data.resumable import set_rng_state
from mmar.eval.evaluate import Evaluator
from mmar.eval.metrics import metric_collection
from mmar.stages.config import optimizer as build_optimizer
from mmar.stages.config import section


@dataclass(frozen=True)
class DatasetInfo:
    """What a stage is told about the prepared data: the tracked joints, the rest skeleton, the
    frame rate and the window."""

    tracked_joints: tuple[int, ...]
    rest_joints: tuple[tuple[float, float, float], ...]
    fps: int = 60
    window: int = 20

    @classmethod
    def of(cls, info: DatasetInfo | Mapping[str, Any]) -> DatasetInfo:
        if isinstance(info, DatasetInfo):
            return info
        missing = [k for k in ("tracked_joints", "rest_joints") if k not in info]
        if missing:
            raise ValueError(f"the dataset description lacks {missing}")
        return cls(
            tuple(int(j) for j in info["tracked_joints"]),
            tuple(tuple(float(v) for v in row) for row in info["rest_joints"]),
            int(info.get("fps", 60)),
            int(info.get("window", 20)),
        )

    @property
    def skeleton(self) -> Skeleton:
        return Skeleton(torch.tensor(self.rest_joints, dtype=torch.float64))

    def as_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class Stage(L.LightningModule):
    Config: ClassVar[type]  # the section dataclass
    product: ClassVar[str] = "model"  # the attribute holding the trained network
    # Whether fit.compile may compile the network (docs/speed.md: where it was measured to work
    # and pay). None: it may; else why not.
    not_compilable: ClassVar[str | None] = (
        "only MAN's stage was measured compiled (1.00-1.21x); torch 2.13's CPU inductor aborts "
        "in the tokenizer's backward (free(): invalid next size) and a GRU gains nothing"
    )

    def __init__(self, config: Mapping[str, Any] | None, dataset: DatasetInfo | Mapping):
        super().__init__()
        self.config = section(self.Config, config)
        self.dataset = DatasetInfo.of(dataset)
        self.skeleton = self.dataset.skeleton
        self.window, self.tracked_joints = self.dataset.window, self.dataset.tracked_joints
        self.frozen: tuple[str, ...] = ()
        self.save_hyperparameters({"config": self.config, "dataset": self.dataset.as_dict()})

    def name(self) -> str:
        return type(self).__name__

    def check_sizes(self, config: Any, what: str = "model", **upstream: Any) -> None:
        """A network config's trackers and window must be the data's, and the sizes an upstream
        network fixes (``upstream``) its (a clear error, not a shape mismatch at the first step)."""
        given = {"tracker_joints": len(self.tracked_joints), "window": self.window, **upstream}
        for key, value in given.items():
            if getattr(config, key, value) != value:
                source = "the upstream network has" if key in upstream else "the data has"
                raise ValueError(
                    f"{self.name()}: {what}.{key}={getattr(config, key)} but {source} {value}"
                )

    # --- upstream networks: frozen, and no part of the checkpoint ----------------------------

    def freeze(self, **networks: nn.Module) -> None:
        """Hold trained upstream networks fixed: in eval mode whatever ``train()`` is told and out
        of checkpoints (put back into one being loaded, so resuming stays strict)."""
        for name, network in networks.items():
            setattr(self, name, network.eval().requires_grad_(False))
        self.frozen = (*self.frozen, *networks)

    def train(self, mode: bool = True):
        super().train(mode)
        for name in self.frozen:
            getattr(self, name).eval()
        return self

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        prefixes = tuple(f"{name}." for name in self.frozen)
        state = checkpoint["state_dict"]
        for key in [k for k in state if k.startswith(prefixes)]:
            del state[key]

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        for name in self.frozen:
            checkpoint["state_dict"].update(getattr(self, name).state_dict(prefix=f"{name}."))

    def setup(self, stage: str) -> None:
        # the random streams as mmar.training.fit_stage found them, whatever the strategy's
        # setup drew or re-seeded since (under DDP: one process's streams on every rank)
        streams = getattr(self, "streams_at_fit", None)
        if stage == "fit" and streams is not None:
            set_rng_state(streams)

    # --- optimisation --------------------------------------------------------------------------

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        # a DDP rank's share of the global batch weighs its loss (mmar.distributed.rank_share)
        weight = batch.pop(RANK_WEIGHT, None) if isinstance(batch, dict) else None
        self._loss_weight = None if weight is None else float(weight)

    def backward(self, loss: Tensor, *args: Any, **kwargs: Any) -> None:
        weight = getattr(self, "_loss_weight", None)
        super().backward(loss if weight is None else loss * weight, *args, **kwargs)

    def parameter_groups(self) -> Sequence[Any]:
        """What the optimiser trains: the product's parameters (a stage may give groups)."""
        return list(self.export().parameters())

    def _stepping_batches(self) -> float:
        """Lightning's ``estimated_stepping_batches`` without its side effect: that property sets
        up (and iterates) the training loader before a checkpoint's loader state is restored,
        which would break an exact resume (mmar.data.resumable)."""
        trainer = self.trainer
        if getattr(trainer, "datamodule", None) is None:
            return trainer.estimated_stepping_batches
        batches = len(trainer.datamodule.train_dataloader())
        limit = trainer.limit_train_batches
        if isinstance(limit, int):
            batches = min(batches, limit)
        elif limit is not None:
            batches = int(batches * limit)
        steps = math.ceil(batches / trainer.accumulate_grad_batches) * (trainer.max_epochs or 0)
        return min(steps, trainer.max_steps) if trainer.max_steps not in (-1, None) else steps

    def configure_gradient_clipping(
        self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None
    ) -> None:
        """Lightning's clipping, and for a fused optimiser (``optim.fused``) under bf16 as well.

        Lightning's mixed-precision plugin refuses to clip for an optimiser that unscales its
        gradients inside its step, since float16's GradScaler leaves them scaled until then. bf16
        and float32 scale nothing: with no scaler the gradients clipped here are the true ones,
        through the same torch function and parameter order as Lightning's."""
        if not gradient_clip_val or getattr(self.trainer.precision_plugin, "scaler", None):
            return super().configure_gradient_clipping(
                optimizer, gradient_clip_val, gradient_clip_algorithm
            )
        params = [p for group in optimizer.param_groups for p in group["params"]]
        if gradient_clip_algorithm == "value":
            torch.nn.utils.clip_grad_value_(params, gradient_clip_val)
        else:
            torch.nn.utils.clip_grad_norm_(params, gradient_clip_val)

    def configure_optimizers(self):
        # Lightning's precision of the attached trainer; none (a stage used alone): float32's
        precision = getattr(self._trainer, "precision", None) or "32-true"
        optimizer = build_optimizer(self.config["optim"], self.parameter_groups(), precision)
        schedule = instantiate(self.config["schedule"], _convert_="all")
        if getattr(schedule.func, "per_step", False):
            total, epochs = self._stepping_batches(), self.trainer.max_epochs
            if not (total < float("inf") and epochs and epochs > 0):
                raise ValueError(
                    f"{self.name()}: the learning-rate schedule needs a Trainer with max_epochs "
                    f"set (got max_epochs={epochs}, {total} steps)"
                )
            scheduler, interval = schedule(optimizer, total_steps=int(total), epochs=epochs), "step"
        else:
            scheduler, interval = schedule(optimizer), "epoch"
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": interval},
        }

    # --- validation ------------------------------------------------------------------------------

    def validate_with(self, predictor: Any, protocol: str = "online") -> None:
        """``self.evaluator``: ``predictor`` through ``protocol`` on the stage's data (window, fps,
        skeleton; None: the stage hands it predictions), scored into ``self.val_metrics``."""
        fps = self.dataset.fps
        self.evaluator = Evaluator(
            predictor, protocol=protocol, window=self.window, fps=fps, skeleton=self.skeleton
        )
        self.val_metrics = metric_collection(fps=fps, prefix="val/")

    def metric_collections(self) -> Sequence[MetricCollection]:
        """The metrics validation updates; logged and reset at the end of every validation."""
        return [m for m in self.children() if isinstance(m, MetricCollection)]

    def on_validation_epoch_end(self) -> None:
        for metrics in self.metric_collections():
            if any(m.update_count for m in metrics.values()):
                self.log_dict({k: v.float() for k, v in metrics.compute().items()})
            metrics.reset()

    def log_terms(self, split: str, total: Tensor, terms: Mapping[str, Tensor], size: int) -> None:
        """``<split>/loss`` (on the progress bar) and each term as ``<split>/loss/<term>``;
        under DDP validation's are the mean of the ranks' (training's are rank 0's)."""
        sync = split != "train"
        self.log(f"{split}/loss", total, batch_size=size, prog_bar=True, sync_dist=sync)
        self.log_dict(
            {f"{split}/loss/{k}": v for k, v in terms.items()}, batch_size=size, sync_dist=sync
        )

    # --- the stage's product -------------------------------------------------------------------

    def export(self) -> nn.Module:
        """The trained network the pipeline saves as the stage's ``model.pt``."""
        return getattr(self, self.product)


def sequence_windows(batch: Mapping, window: int, keys: tuple[str, ...]) -> dict[str, Tensor]:
    """The consecutive whole windows ``[N, window, ...]`` of a one-sequence batch (``N`` may be 0)."""
    frames = batch[keys[0]].shape[1]
    count = frames // window
    return {key: batch[key][0, : count * window].unflatten(0, (count, window)) for key in keys}
