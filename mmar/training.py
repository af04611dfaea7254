"""Training one stage with a Lightning Trainer, resumable from its last checkpoint.

The checkpoint lives in the stage's cache entry (not in the job's output folder), so a rerun of an
interrupted job — or any other job that needs the same stage — continues where training stopped.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import (
    Callback,
    LearningRateMonitor,
    ModelCheckpoint,
    TQDMProgressBar,
)

from mmar.stage_cache import StageEntry

log = logging.getLogger(__name__)

# Checkpoints are read with weights_only=True; MultiStepLR keeps its milestones in a Counter.
torch.serialization.add_safe_globals([Counter])


def stage_precision(trainer: Mapping[str, Any], fit: Mapping[str, Any]) -> str:
    """The stage's own ``fit.precision`` where it sets one (the release trains its VQ-VAE in
    float32 under any trainer), else the trainer's."""
    return str(fit.get("precision") or trainer.get("precision", "32-true"))


class StageProgressBar(TQDMProgressBar):
    """Lightning's bar, naming the stage and counting epochs from 1 ("tokenizer 3/12")."""

    def __init__(self, stage: str):
        super().__init__()
        self.stage = stage

    def on_train_epoch_start(self, trainer: L.Trainer, *args) -> None:
        super().on_train_epoch_start(trainer, *args)
        self.train_progress_bar.set_description(
            f"{self.stage} {trainer.current_epoch + 1}/{trainer.max_epochs}"
        )


def make_trainer(
    entry: StageEntry,
    trainer: Mapping[str, Any],
    fit: Mapping[str, Any],
    loggers: Sequence[Any] | bool = False,
    callbacks: Sequence[Callback] = (),
    progress: bool = True,
) -> L.Trainer:
    """A Trainer for one stage: ``trainer`` = hardware (conf/trainer), ``fit`` = the stage's schedule."""
    # The newest checkpoint only (top-1 without a monitor), and last.ckpt linking to it: a kill while
    # writing a new one leaves the link on the previous, complete file.
    steps = fit.get("checkpoint_every_steps")
    checkpoint = ModelCheckpoint(
        dirpath=entry.checkpoint_dir, filename="{epoch}-{step}", save_top_k=1, save_last="link",
        every_n_epochs=None if steps else 1, every_n_train_steps=steps, save_on_train_epoch_end=True,
    )  # fmt: skip
    return L.Trainer(
        accelerator=trainer.get("accelerator", "cpu"),
        devices=trainer.get("devices", 1),
        strategy=trainer.get("strategy", "auto"),
        precision=stage_precision(trainer, fit),
        max_epochs=int(fit["epochs"]),
        gradient_clip_val=fit.get("grad_clip"),
        check_val_every_n_epoch=int(fit.get("val_every") or 1),
        logger=list(loggers) if loggers else False,
        # the learning rate beside the losses, wherever they are logged
        callbacks=[
            checkpoint,
            *([LearningRateMonitor("step")] if loggers else []),
            *([StageProgressBar(entry.name)] if progress else []),
            *callbacks,
        ],
        default_root_dir=entry.path,
        enable_progress_bar=progress,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        log_every_n_steps=int(fit.get("log_every", 10)),
        deterministic=False,
    )


def fit_stage(
    module: L.LightningModule,
    datamodule: L.LightningDataModule,
    entry: StageEntry,
    trainer: L.Trainer,
) -> None:
    """Fit, resuming from the entry's last checkpoint if an earlier run was interrupted."""
    resume = entry.last_checkpoint
    if resume is not None:
        log.info("stage %s: resuming from %s", entry.name, resume)
    trainer.fit(module, datamodule=datamodule, ckpt_path=resume, weights_only=True)
    if trainer.interrupted:
        raise KeyboardInterrupt(
            f"stage {entry.name} interrupted; rerun to resume from its checkpoint"
        )
