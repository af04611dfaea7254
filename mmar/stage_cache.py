"""Content-addressed stage cache (docs/contributing.md).

A trained stage lives in ``<cache>/stages/<name>/<key>/`` where ``key`` hashes everything that
determines its weights: its own config without the cadence of validation, logging and
checkpoints (:data:`mmar.stages.config.CADENCE`), the data fingerprint, the seed, the precision
and the keys of the stages it was trained from. A sweep over generator or refiner ablations therefore trains the tokenizer once. The
folder holds ``model.pt`` (the finished product — its presence means "done"), ``spec.json`` (what was
hashed, for humans), ``checkpoints/last.ckpt`` while training (resume after an interrupt) and
``.lock``: jobs that need the same stage at the same time wait on it instead of training it twice.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from mmar.models.checkpoint import load_model, save_model
from mmar.utils import atomic_write, stable_hash, write_json

log = logging.getLogger(__name__)
CACHE_VERSION = 4  # bump when a stage's training changes in a way its config does not show


@dataclass(frozen=True)
class StageEntry:
    name: str
    key: str
    path: Path

    @property
    def model_file(self) -> Path:
        return self.path / "model.pt"

    @property
    def history_file(self) -> Path:
        """Every metric the stage logged while training (:class:`mmar.loggers.StageHistory`)."""
        return self.path / "history.jsonl"

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def last_checkpoint(self) -> Path | None:
        last = self.checkpoint_dir / "last.ckpt"
        return last if last.is_file() else None

    @property
    def done(self) -> bool:
        return self.model_file.is_file()

    @property
    def info(self) -> dict[str, Any]:
        """What training recorded about the stage (parameter count, seconds, ...)."""
        path = self.path / "info.json"
        return json.loads(path.read_text()) if path.is_file() else {}

    def save(self, model: nn.Module, info: Mapping[str, Any]) -> None:
        """Store the stage's network atomically: a crash never leaves a half-written model.pt."""
        write_json(self.path / "info.json", dict(info))
        with atomic_write(self.model_file) as tmp:
            save_model(model, tmp)

    def load(self) -> nn.Module:
        """The stage's trained network, frozen."""
        return load_model(self.model_file)


def stage_entry(
    cache: Path, name: str, config: Any, data_fingerprint: str, upstream: Mapping[str, str]
) -> StageEntry:
    """The cache entry of a stage: its key hashes config, data and upstream keys."""
    spec = {
        "stage": name, "config": config, "data": data_fingerprint, "upstream": dict(upstream),
        "cache_version": CACHE_VERSION,
    }  # fmt: skip
    key = stable_hash(spec)
    entry = StageEntry(name, key, Path(cache) / "stages" / name / key)
    entry.path.mkdir(parents=True, exist_ok=True)
    if not (entry.path / "spec.json").is_file():
        write_json(entry.path / "spec.json", spec)
    return entry


@contextlib.contextmanager
def locked(entry: StageEntry) -> Iterator[None]:
    """Hold the entry's lock (an advisory ``flock``; released if the holder dies)."""
    with open(entry.path / ".lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("stage %s/%s is being trained by another job; waiting", entry.name, entry.key)
            started = time.monotonic()
            fcntl.flock(handle, fcntl.LOCK_EX)
            log.info(
                "waited %.0f s for stage %s/%s", time.monotonic() - started, entry.name, entry.key
            )
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
