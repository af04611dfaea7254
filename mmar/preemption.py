"""A cluster's preemption (or time-limit) signal, turned into a checkpoint the requeued job resumes
from exactly.

Under Hydra's submitit launcher (``hydra/launcher=slurm|local``) submitit handles the signal
(``SIGUSR2`` unless ``SUBMITIT_PREEMPT_SIGNAL`` names another): it requeues the job and exits on
the spot, wherever the training is. :class:`Preemption` puts itself in front of that handler
while a stage trains: the signal is noted, the step under way finishes, a checkpoint is written
at that batch boundary (at an epoch's end, the epoch's own checkpoint after validation is the
one), and then submitit's handler requeues. The requeued job reruns the same config, finds the
stage's newest checkpoint and resumes from it (:mod:`mmar.data.resumable`). With no handler
installed for the signal (not under submitit) it does nothing.
"""

from __future__ import annotations

import logging
import os
import signal
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Callback, ModelCheckpoint

from mmar.stage_cache import StageEntry

log = logging.getLogger(__name__)
LINK = "last-preempted.ckpt"


def preemption_signal() -> signal.Signals:
    """The signal submitit treats as preemption or time-out (its own setting, USR2 by default)."""
    name = os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2")
    return getattr(signal, f"SIG{name}", signal.SIGUSR2)


class Preemption(Callback):
    """Defer the preemption signal to the next batch end of a stage's training, checkpoint there,
    then hand the signal to the handler it deferred (submitit's: requeue and exit)."""

    def __init__(self, entry: StageEntry):
        self.entry, self.signum = entry, preemption_signal()
        self._handler: Any = None  # the handler deferred to; None: not installed
        self._pending: tuple[int, Any] | None = None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        handler = signal.getsignal(self.signum)
        if callable(handler):  # someone requeues on it (submitit)
            self._handler = handler
            signal.signal(self.signum, self._note)

    def _note(self, signum: int, frame: Any) -> None:
        log.warning("stage %s: %s received; checkpointing after this step", self.entry.name,
                    signal.Signals(signum).name)  # fmt: skip
        self._pending = (signum, frame)

    def _asked(self, trainer: L.Trainer) -> bool:
        # every rank must agree, as they write the checkpoint together
        pending = self._pending is not None
        return trainer.strategy.reduce_boolean_decision(pending, all=False)

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any, **kwargs: Any) -> None:
        if self._handler is None or trainer.fit_loop.epoch_loop.batch_progress.is_last_batch:
            return  # the epoch's end: its checkpoint follows validation (on_train_epoch_end)
        if self._asked(trainer):
            epoch, step = trainer.current_epoch, trainer.global_step
            path = self.entry.checkpoint_dir / f"preempted-epoch={epoch}-step={step}.ckpt"
            trainer.save_checkpoint(path)
            ModelCheckpoint._link_checkpoint(trainer, str(path), str(path.with_name(LINK)))
            log.warning("stage %s: checkpoint %s written; requeueing", self.entry.name, path.name)
            self._hand_over()

    # Lightning runs checkpoint callbacks last, so an epoch's own checkpoint (after validation)
    # is written only once the next epoch starts, or the training ends.
    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._handler is not None and self._asked(trainer):
            self._hand_over()

    def _hand_over(self) -> None:
        handler, (signum, frame) = self._handler, self._pending or (self.signum, None)
        self._restore()
        handler(signum, frame)

    def _restore(self) -> None:
        if self._handler is not None:
            signal.signal(self.signum, self._handler)
            self._handler, self._pending = None, None

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._handler is not None and self._asked(trainer):
            self._hand_over()  # the stage's last checkpoint is whole; the requeued job saves it
        self._restore()

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, error) -> None:
        self._restore()
