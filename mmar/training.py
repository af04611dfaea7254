"""Training one stage with a Lightning Trainer, resumable from its last checkpoint.

The checkpoint lives in the stage's cache entry (not in the job's output folder), so a rerun of an
interrupted job — or any other job that needs the same stage — continues where training stopped.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Mapping, Sequence
from datetime import timedelta
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import (
    Callback,
    LearningRateMonitor,
    ModelCheckpoint,
    TQDMProgressBar,
)

from mmar.allocator import retain_freed_memory
from mmar.autoprecision import resolve as resolve_precision
from mmar.data.resumable import rng_state
from mmar.preemption import Preemption
from mmar.stage_cache import StageEntry, resume_checkpoint

log = logging.getLogger(__name__)

# Checkpoints are read with weights_only=True; MultiStepLR keeps its milestones in a Counter.
torch.serialization.add_safe_globals([Counter])


def stage_precision(trainer: Mapping[str, Any], fit: Mapping[str, Any]) -> str:
    """The stage's own ``fit.precision`` where it sets one (the release trains its VQ-VAE in
    float32 under any trainer), else the trainer's; ``auto``: the faster of float32 and bf16
    mixed precision on this machine (:mod:`mmar.autoprecision`), so the stage's cache key names
    what it trained in."""
    precision = str(fit.get("precision") or trainer.get("precision", "32-true"))
    return resolve_precision(precision, str(trainer.get("accelerator", "cpu")))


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


class MidEpochCheckpoint(ModelCheckpoint):
    """A checkpoint within an epoch (every n steps or minutes), never on an epoch's last batch: the
    epoch-end one follows it there, after validation, which a resume must not skip."""

    def on_train_batch_end(self, trainer: L.Trainer, *args, **kwargs) -> None:
        if not trainer.fit_loop.epoch_loop.batch_progress.is_last_batch:
            super().on_train_batch_end(trainer, *args, **kwargs)

    # Epoch and training ends belong to the epoch-end checkpoint: Lightning would also write a
    # full "last" file there for a callback that has not saved yet.
    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        pass

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        pass

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        pass


def checkpoint_callbacks(entry: StageEntry, fit: Mapping[str, Any]) -> list[ModelCheckpoint]:
    """The epoch-end checkpoint and, when ``fit`` asks for them, step and wall-time ones.

    Each keeps only its newest file and a ``last*.ckpt`` link to it, moved only once a new file is
    complete: a kill while one is written leaves every link on a whole file, and the resume takes
    the newest (:attr:`mmar.stage_cache.StageEntry.last_checkpoint`).
    """
    common = dict(
        dirpath=entry.checkpoint_dir, save_top_k=1, save_last="link", enable_version_counter=False
    )
    callbacks = [
        ModelCheckpoint(filename="{epoch}-{step}", every_n_epochs=1, save_on_train_epoch_end=True,
                        **common),
    ]  # fmt: skip
    if fit.get("checkpoint_every_steps"):
        every = int(fit["checkpoint_every_steps"])
        callbacks.append(
            MidEpochCheckpoint(filename="steps-{epoch}-{step}", every_n_train_steps=every, **common)
        )
    if fit.get("checkpoint_every_minutes"):
        interval = timedelta(minutes=float(fit["checkpoint_every_minutes"]))
        callbacks.append(
            MidEpochCheckpoint(
                filename="time-{epoch}-{step}", train_time_interval=interval, **common
            )
        )
    for callback in callbacks[1:]:  # a link of its own: last-steps.ckpt, last-time.ckpt
        callback.CHECKPOINT_NAME_LAST = f"last-{callback.filename.split('-')[0]}"
    return callbacks


def make_trainer(
    entry: StageEntry,
    trainer: Mapping[str, Any],
    fit: Mapping[str, Any],
    loggers: Sequence[Any] | bool = False,
    callbacks: Sequence[Callback] = (),
    progress: bool = True,
) -> L.Trainer:
    """A Trainer for one stage: ``trainer`` = hardware (conf/trainer), ``fit`` = the stage's schedule."""
    checkpoints = checkpoint_callbacks(entry, fit)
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
            *checkpoints,
            Preemption(entry),
            *([LearningRateMonitor("step")] if loggers else []),
            *([StageProgressBar(entry.name)] if progress else []),
            *callbacks,
        ],
        default_root_dir=entry.path,
        num_nodes=int(trainer.get("num_nodes", 1)),
        # the DataModule shares the data out itself (mmar.data.datamodule, MotionDataModule.ranks)
        use_distributed_sampler=False,
        enable_progress_bar=progress,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        log_every_n_steps=int(fit.get("log_every", 10)),
        deterministic=False,
    )


def resume_point(entry: StageEntry) -> tuple[Path | None, dict | None]:
    """The checkpoint an interrupted training of ``entry`` resumes from (None: a fresh start;
    a damaged one is moved aside with a warning and the next newest tried) and where it is
    (checkpoint file, epoch, global step), read once."""
    resume = resume_checkpoint(entry)
    if resume is None:
        return None, None
    saved = torch.load(resume, map_location="cpu", weights_only=True, mmap=True)
    where = {
        "checkpoint": resume.resolve().name, "epoch": int(saved.get("epoch", 0)),
        "step": int(saved.get("global_step", 0)),
    }  # fmt: skip
    return resume, where


def fit_stage(
    module: L.LightningModule,
    datamodule: L.LightningDataModule,
    entry: StageEntry,
    trainer: L.Trainer,
    resume: Path | None = None,
) -> None:
    """Fit, resuming from ``resume`` (:func:`resume_point`) if an earlier run was interrupted."""
    if resume is not None:
        log.info("stage %s: resuming from %s", entry.name, resume.resolve().name)
    retain_freed_memory()  # large activations reused, not page-faulted in every step
    # Lightning's DDP re-seeds every process as it sets up (reset_seed); the fit must go on
    # from the random streams as they are now, as it does on one process (Stage.setup).
    module.streams_at_fit = rng_state()
    trainer.fit(module, datamodule=datamodule, ckpt_path=resume, weights_only=True)
    if trainer.interrupted:
        raise KeyboardInterrupt(
            f"stage {entry.name} interrupted; rerun to resume from its checkpoint"
        )
