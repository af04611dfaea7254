"""Content-addressed stage cache (docs/contributing.md).

A trained stage lives in ``<cache>/stages/<name>/<key>/`` where ``key`` hashes everything that
determines its weights: its own config without the cadence of validation, logging and
checkpoints (:data:`mmar.stages.config.CADENCE`), the data fingerprint, the seed, the precision
and the keys of the stages it was trained from. A sweep over generator or refiner ablations therefore trains the tokenizer once. The
folder holds ``model.pt`` (the finished product — its presence means "done"), ``spec.json`` (what was
hashed, for humans), ``checkpoints/last.ckpt`` while training (resume after an interrupt) and
``.lock``: jobs that need the same stage at the same time wait on it instead of training it twice.

Damage is found, not tripped over: ``info.json`` records model.pt's SHA-256 and size when the stage
is saved, and the file is checked against them whenever the entry is found done or loaded (an
entry saved before digests were recorded is checked by a ``weights_only`` read instead);
``last.ckpt`` is read ``weights_only`` before training resumes from it (:func:`resume_checkpoint`).
A damaged file is named in a warning and moved aside (``<name>.damaged``); the stage is trained
again (from the start) by the job that found it.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from mmar.data.store import locked_file, move_aside
from mmar.models.checkpoint import ModelFileError, load_model, read_weights, save_model
from mmar.utils import atomic_write, file_digest, stable_hash, write_json

log = logging.getLogger(__name__)
CACHE_VERSION = 4  # bump when a stage's training changes in a way its config does not show
DIGEST, SIZE = "model_sha256", "model_bytes"  # what info.json records of model.pt
# model.pt files found intact in this process: path -> (inode, size, mtime_ns, recorded digest)
_INTACT: dict[Path, tuple] = {}


class StageFileError(ModelFileError):
    """A stage's model.pt that is damaged (it has been moved aside; rerun training)."""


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
        """The newest checkpoint: each checkpoint callback keeps a ``last*.ckpt`` link to its own
        newest file (:func:`mmar.training.checkpoint_callbacks`); the most recently written wins."""
        links = self.last_checkpoints
        return links[0] if links else None

    @property
    def last_checkpoints(self) -> list[Path]:
        """Every ``last*.ckpt`` whose file is there, newest first."""
        found = [p for p in self.checkpoint_dir.glob("last*.ckpt") if p.is_file()]
        return sorted(found, key=lambda p: p.stat().st_mtime_ns, reverse=True)

    @property
    def done(self) -> bool:
        """model.pt is there and intact; a damaged one is moved aside (a warning names it), and
        the stage is not done: it is trained again."""
        if not self.model_file.is_file():
            return False
        problem = self.damage()
        if problem:
            move_aside(self.model_file, problem, f"stage {self.name} will be trained again")
        return problem is None

    @property
    def info(self) -> dict[str, Any]:
        """What training recorded about the stage (parameter count, seconds, ...); {} if nothing
        readable was."""
        path = self.path / "info.json"
        try:
            info = json.loads(path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as err:
            log.warning("%s: unreadable (%s); the stage's record is ignored", path, err)
            return {}
        return info if isinstance(info, dict) else {}

    def damage(self) -> str | None:
        """What is wrong with model.pt (None: intact), against the digest info.json recorded
        when the stage was saved, or by a ``weights_only`` read where none was recorded."""
        path = self.model_file
        try:
            # the file before info.json: a save writes info.json before it renames model.pt in
            stat = path.stat()
            seen = (stat.st_ino, stat.st_size, stat.st_mtime_ns)
            if _INTACT.get(path, (None,))[:3] == seen:
                return None
            digest = file_digest(path) if stat.st_size else ""
        except OSError as err:
            return f"unreadable ({err.strerror})"
        info = self.info
        expected, size = info.get(DIGEST), info.get(SIZE)
        if stat.st_size == 0:
            return "empty file (0 bytes)"
        if expected is None:  # saved before digests were recorded: it must read back
            try:
                payload = read_weights(path)
            except ModelFileError as err:
                return str(err).removeprefix(f"{path}: ")
            if not isinstance(payload, dict) or "state_dict" not in payload:
                return "not a model file (no state_dict)"
        elif size is not None and stat.st_size != size:
            return f"{stat.st_size} bytes where {size} were saved (truncated or overwritten)"
        elif digest != expected:
            return "its SHA-256 is not the one recorded when it was saved (overwritten or corrupt)"
        _INTACT[path] = (*seen, expected)
        return None

    def save(self, model: nn.Module, info: Mapping[str, Any]) -> None:
        """Store the stage's network atomically: a crash never leaves a half-written model.pt.
        info.json (with model.pt's digest and size) is written just before model.pt is renamed in."""
        with atomic_write(self.model_file) as tmp:
            save_model(model, tmp)
            digest = {DIGEST: file_digest(tmp), SIZE: tmp.stat().st_size}
            write_json(self.path / "info.json", {**info, **digest})

    def load(self) -> nn.Module:
        """The stage's trained network, frozen; a damaged model.pt is moved aside and named in a
        :class:`StageFileError`."""
        problem = self.damage() if self.model_file.is_file() else None
        if problem:
            move_aside(self.model_file, problem, f"rerun training to train stage {self.name} again")
            raise StageFileError(
                f"{self.model_file}: {problem}; moved aside: rerun training to train stage "
                f"{self.name} again"
            )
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
    """Hold the entry's lock (an advisory ``flock``; released if the holder dies). In a read-only
    cache a done entry is reused without it (:func:`mmar.data.store.locked_file`)."""
    with locked_file(entry.path / ".lock", f"stage {entry.name}/{entry.key}", lambda: entry.done):
        yield


def resume_checkpoint(entry: StageEntry) -> Path | None:
    """The entry's newest checkpoint that reads back as one (``weights_only``), else None: a
    damaged one (and the file its link names) is moved aside with a warning and the next newest
    is tried; with none left the stage trains from the start."""
    for last in entry.last_checkpoints:
        try:
            checkpoint = read_weights(last)
            if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
                raise ModelFileError(f"{last}: not a training checkpoint (no state_dict)")
        except ModelFileError as err:
            problem = str(err).removeprefix(f"{last}: ")
            then = f"stage {entry.name} resumes from an older checkpoint or trains from the start"
            target = last.resolve()
            if last.is_symlink():  # save_last="link": the damaged bytes are the linked file's
                move_aside(target, problem, f"it is what {last.name} links to; {then}")
                last.unlink(missing_ok=True)
            else:
                move_aside(last, problem, then)
            continue
        return last
    return None
