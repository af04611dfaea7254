"""A Lightning callback the distributed tests train with (``+callbacks.probe``): what each rank
saw and ended with, written per stage and rank, and a gate that holds rank 0's first stage."""

from __future__ import annotations

import os
import time
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback

from mmar.preemption import preemption_signal


class RankProbe(Callback):
    """Per step: the batch size and the gradients the optimiser gets (after DDP's all-reduce);
    per validation: the logged ``val/`` metrics; at the end: the trained network's state.

    ``hold``: rank 0 of the tokenizer stage writes ``<out>/held`` when it starts training and
    waits for ``<out>/go``, so a test can start a second job while it holds the stage lock.
    """

    def __init__(self, out: str, hold: bool = False):
        self.out, self.hold = Path(out), hold
        self.sizes, self.grads, self.val, self.restarted = [], [], [], 0.0

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        if self.hold and trainer.is_global_zero and self._stage(pl_module) == "TokenizerStage":
            (self.out / "held").touch()
            deadline = time.monotonic() + 120
            while not (self.out / "go").exists() and time.monotonic() < deadline:
                time.sleep(0.1)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.sizes.append(len(batch["targets"]))

    def on_before_optimizer_step(self, trainer, pl_module, optimizer) -> None:
        grads = [p.grad.flatten() for p in pl_module.parameters() if p.grad is not None]
        self.grads.append(torch.cat(grads).detach().clone())

    def on_train_batch_end(self, trainer, pl_module, *args, **kwargs) -> None:
        self.restarted += float(trainer.callback_metrics.get("train/restarted", 0.0))

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        metrics = trainer.callback_metrics
        self.val.append({k: float(v) for k, v in metrics.items() if k.startswith("val/")})

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        state = {k: v.detach().clone() for k, v in pl_module.export().state_dict().items()}
        probe = {"sizes": self.sizes, "grads": self.grads, "val": self.val,
                 "restarted": self.restarted, "state": state, "world": trainer.world_size}  # fmt: skip
        name = f"{self._stage(pl_module)}-rank{trainer.global_rank}.pt"
        torch.save(probe, self.out / name)

    @staticmethod
    def _stage(module: L.LightningModule) -> str:
        return type(module).__name__


class Preempt(Callback):
    """Send this process the cluster's preemption signal after ``step`` optimizer steps, once
    (``<marker>`` remembers it across the requeue)."""

    def __init__(self, step: int, marker: str):
        self.step, self.marker = step, Path(marker)

    def on_train_batch_end(self, trainer: L.Trainer, *args, **kwargs) -> None:
        if trainer.global_step == self.step and not self.marker.exists():
            self.marker.touch()
            os.kill(os.getpid(), preemption_signal())
