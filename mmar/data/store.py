"""The processed store: one folder per protocol split, memory-mappable, with a manifest.

Layout of a store directory::

    manifest.json            what was prepared: config, skeleton, sources (size, mtime, sha256), counts
                             (listed, kept, failed per split), every store file (size, mtime, sha256)
    report.json              per-sequence failures of the last preparation
    <split>/<field>.npy      every sequence of the split concatenated along frames (float32)
    <split>/offsets.npy      [n_sequences + 1] int64 frame offsets
    <split>/names.json       AMASS-relative path of each sequence

Plain ``.npy`` files load with ``allow_pickle=False`` and ``mmap_mode="r"``: DataLoader workers map the
same pages from the OS cache instead of each holding a copy, and opening a split costs no reading.

A store (or a stage of :mod:`mmar.stage_cache`) is written under an advisory lock
(:func:`locked_file`), and a file found damaged is moved aside (:func:`move_aside`) to be made again.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mmar.body import Skeleton
from mmar.data.features import MotionFeatures
from mmar.utils import atomic_write, file_digest, write_json

log = logging.getLogger(__name__)
MANIFEST = "manifest.json"
STORE_VERSION = 1
DAMAGED = ".damaged"  # the suffix of a file moved aside by :func:`move_aside`


class StoreError(RuntimeError):
    """A store that is missing, incomplete or from another version."""


class CacheNotWritable(PermissionError):
    """The lock of something not yet complete cannot be taken: the cache is read-only."""


@contextlib.contextmanager
def locked_file(
    path: Path, what: str, complete: Callable[[], bool] | None = None
) -> Iterator[None]:
    """Hold ``path`` as an advisory ``flock`` (released if the holder dies); a second job waits.

    Where the lock file cannot be opened for writing (a read-only cache) and ``complete()`` says
    that ``what`` it guards is finished, go on without the lock: a finished store or stage is only
    read, never rewritten in place. Otherwise :class:`CacheNotWritable` says which file and why.
    """
    handle, problem = None, None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(path, "a")  # closed below, after the yield
    except OSError as err:
        problem = err.strerror or str(err)
    if handle is None:
        if complete is not None and complete():
            log.info("%s is complete and %s is not writable (%s): reused without the lock",
                     what, path, problem)  # fmt: skip
            yield
            return
        raise CacheNotWritable(
            f"{path}: cannot open the lock of {what} for writing ({problem}), and {what} is not "
            "complete: make the cache writable (or point paths.cache_dir at a writable one)"
        )
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("%s is being made by another job; waiting (%s)", what, path)
            started = time.monotonic()
            fcntl.flock(handle, fcntl.LOCK_EX)
            log.info("waited %.0f s for %s", time.monotonic() - started, what)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def move_aside(path: Path, problem: str, then: str) -> Path | None:
    """Log a warning naming the damaged ``path`` and its ``problem``, and rename it to
    ``<name>.damaged`` (kept for a look, never read again); ``then``: what happens next. Returns
    where it went (None where it could not be moved, e.g. a read-only cache: the warning says so)."""
    target = path.with_name(path.name + DAMAGED)
    try:
        os.replace(path, target)
    except FileNotFoundError:  # nothing to move (a missing file is the damage)
        log.warning("damaged %s: %s; %s", path, problem, then)
        return None
    except OSError as err:
        log.warning("damaged file %s: %s; it could not be moved aside (%s); %s",
                    path, problem, err.strerror, then)  # fmt: skip
        return None
    log.warning("damaged file %s: %s; moved aside to %s; %s", path, problem, target.name, then)
    return target


def read_manifest(path: Path) -> dict[str, Any]:
    """The store's parsed manifest; :class:`StoreError` (naming the file) if it is not one."""
    manifest_path = path / MANIFEST
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        raise StoreError(
            f"{path}: not a prepared store (no {MANIFEST}); run `mmar prepare` first"
        ) from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise StoreError(f"{manifest_path}: not a readable manifest ({err})") from None
    if not isinstance(manifest, dict):
        raise StoreError(f"{manifest_path}: not a manifest (holds a {type(manifest).__name__})")
    return manifest


def store_damage(path: Path, manifest: Mapping[str, Any]) -> list[tuple[Path, str]]:
    """The store's files that are missing or not as preparation wrote them, each with its problem.

    A manifest lists every file's size, mtime and SHA-256 (:func:`write_split`): a size that
    differs is damage, and so is content whose mtime changed and whose digest differs. A store
    prepared before files were listed is checked by its structure: each ``.npy`` header, the
    file's size against it, the frames against the offsets and the names against their count.
    """
    try:
        files = manifest.get("files")
        if files is None:
            return _structure_damage(path, list(manifest["counts"]))
        problems = []
        for name, record in files.items():
            file = path / name
            try:
                stat = file.stat()
            except FileNotFoundError:
                problems.append((file, "missing"))
                continue
            if stat.st_size != record["size"]:
                problems.append((file, f"{stat.st_size} bytes where {record['size']} were written"))
            elif stat.st_mtime_ns != record["mtime_ns"] and file_digest(file) != record["sha256"]:
                problems.append((file, "its content is not what was written (SHA-256 differs)"))
        return problems
    except (AttributeError, KeyError, TypeError) as err:
        return [(path / MANIFEST, f"not a complete manifest ({type(err).__name__}: {err})")]


def _structure_damage(path: Path, splits: list[str]) -> list[tuple[Path, str]]:
    problems = []
    for split in splits:
        folder = path / split
        try:
            offsets = np.load(folder / "offsets.npy", allow_pickle=False)
            frames = int(offsets[-1])
        except Exception as err:  # unreadable in any way: the split is redone
            problems.append((folder / "offsets.npy", f"unreadable ({type(err).__name__}: {err})"))
            continue
        try:
            names = json.loads((folder / "names.json").read_text())
            if len(names) != len(offsets) - 1:
                problems.append((folder / "names.json", f"{len(names)} names for {len(offsets) - 1} sequences"))  # fmt: skip
        except (OSError, ValueError, TypeError) as err:
            problems.append((folder / "names.json", f"unreadable ({type(err).__name__}: {err})"))
        found = {f.stem: f for f in folder.glob("*.npy") if not f.name.startswith(".")}
        missing = set(MotionFeatures.field_names()) - set(found)
        problems += [(folder / f"{name}.npy", "missing") for name in sorted(missing)]
        for stem, file in sorted(found.items()):
            problem = _npy_problem(file, None if stem == "offsets" else frames)
            if problem:
                problems.append((file, problem))
    return problems


def _npy_problem(file: Path, frames: int | None) -> str | None:
    """What is wrong with a ``.npy`` file's header or size (None: consistent)."""
    try:
        with open(file, "rb") as f:
            read = {(1, 0): np.lib.format.read_array_header_1_0}
            version = np.lib.format.read_magic(f)
            shape, _, dtype = read.get(version, np.lib.format.read_array_header_2_0)(f)
            start = f.tell()
    except Exception as err:  # a garbled header
        return f"not a readable .npy file ({type(err).__name__}: {err})"
    expected = start + math.prod(shape) * dtype.itemsize
    size = file.stat().st_size
    if size != expected:
        return f"{size} bytes where its header says {expected}"
    if frames is not None and (not shape or shape[0] != frames):
        return f"shape {shape} where the split has {frames} frames"
    return None


def write_split(
    split_dir: Path, parts: Iterable[tuple[str, dict[str, np.ndarray]]], total: int
) -> dict[str, dict[str, Any]]:
    """Stream sequences (name, field arrays) into the split's concatenated arrays; returns every
    file written, ``{file name: {"size", "mtime_ns", "sha256"}}``, for the manifest.

    Only one sequence is in memory at a time: each output is a ``.npy`` header for the final size
    (``total`` frames) followed by the sequences' bytes appended in order (hashed on the way), then
    renamed into position when complete. Plain appends, not a writable memory map: the map's dirty
    pages would count as this process's resident memory and grow with the dataset. The temporary
    files have unique names (:func:`mmar.utils.atomic_write`): nothing of another writer is touched.
    """
    split_dir.mkdir(parents=True, exist_ok=True)
    names, offsets, outputs = [], [0], {}
    with contextlib.ExitStack() as files:
        for name, arrays in parts:
            length = len(next(iter(arrays.values())))
            for key, value in arrays.items():
                if key not in outputs:
                    tmp = files.enter_context(atomic_write(split_dir / f"{key}.npy"))
                    outputs[key] = files.enter_context(_open_npy(tmp, (total, *value.shape[1:])))
                outputs[key].write(np.ascontiguousarray(value, dtype=np.float32).tobytes())
            names.append(name)
            offsets.append(offsets[-1] + length)
        if offsets[-1] != total:
            raise StoreError(f"{split_dir}: expected {total} frames, wrote {offsets[-1]}")
        digests = {f"{key}.npy": out.digest.hexdigest() for key, out in outputs.items()}
    with atomic_write(split_dir / "offsets.npy") as tmp:
        np.save(tmp, np.asarray(offsets, dtype=np.int64))
    write_json(split_dir / "names.json", names)
    for name in ("offsets.npy", "names.json"):
        digests[name] = file_digest(split_dir / name)
    return {name: {**file_record(split_dir / name), "sha256": digest} for name, digest in digests.items()}  # fmt: skip


def file_record(path: Path) -> dict[str, int]:
    """A file's size and mtime, as the manifest records them."""
    stat = path.stat()
    return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


class _HashedFile:
    """A binary file opened for writing that hashes what is written (the ``.npy`` of a split)."""

    def __init__(self, path: Path):
        self.handle = open(path, "wb")  # closed by __exit__
        self.digest = hashlib.sha256()

    def write(self, data: bytes) -> int:
        self.digest.update(data)
        return self.handle.write(data)

    def __enter__(self) -> _HashedFile:
        return self

    def __exit__(self, *exc) -> None:
        self.handle.close()


def _open_npy(path: Path, shape: tuple[int, ...]) -> _HashedFile:
    """A float32 ``.npy`` file of ``shape`` opened after its header, for the data to be appended."""
    out = _HashedFile(path)
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)), "fortran_order": False}
    np.lib.format.write_array_header_1_0(out, {**header, "shape": shape})
    return out


@dataclass
class StoreSplit:
    """A split of a store, memory-mapped. Pickles as its path, so workers re-map instead of copying."""

    path: Path

    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.path = state["path"]

    @cached_property
    def offsets(self) -> np.ndarray:
        return np.load(self.path / "offsets.npy", allow_pickle=False)

    @cached_property
    def names(self) -> list[str]:
        return json.loads((self.path / "names.json").read_text())

    @cached_property
    def fields(self) -> dict[str, np.ndarray]:
        return {
            f.stem: np.load(f, mmap_mode="r", allow_pickle=False)
            for f in sorted(self.path.glob("*.npy"))
            if f.stem != "offsets" and not f.name.startswith(".")  # not another writer's temporary
        }

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    @property
    def num_frames(self) -> int:
        return int(self.offsets[-1])

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def sequence(self, index: int) -> dict[str, np.ndarray]:
        """All fields of one sequence (memory-mapped views)."""
        start, stop = self.offsets[index], self.offsets[index + 1]
        return {key: arr[start:stop] for key, arr in self.fields.items()}

    def features(self, index: int) -> MotionFeatures:
        arrays = self.sequence(index)
        return MotionFeatures(**{k: np.asarray(arrays[k]) for k in MotionFeatures.field_names()})


@dataclass
class MotionStore:
    """A prepared store directory; :meth:`open` checks it is complete."""

    path: Path
    manifest: dict

    @classmethod
    def open(cls, path: str | Path) -> MotionStore:
        path = Path(path)
        manifest = read_manifest(path)
        if manifest.get("store_version") != STORE_VERSION:
            raise StoreError(
                f"{path}: store version {manifest.get('store_version')} != {STORE_VERSION}; prepare again"
            )
        return cls(path, manifest)

    @property
    def splits(self) -> list[str]:
        return list(self.manifest["counts"])

    def split(self, name: str) -> StoreSplit:
        if name not in self.manifest["counts"]:
            raise StoreError(f"{self.path}: no split {name!r} (has {', '.join(self.splits)})")
        return StoreSplit(self.path / name)

    @property
    def tracked_joints(self) -> tuple[int, ...]:
        return tuple(self.manifest["tracked_joints"])

    @property
    def skeleton(self) -> Skeleton:
        """The skeleton the store's ground truth was posed with (its manifest's rest joints)."""
        record = self.manifest["skeleton"]
        rest = torch.tensor(record["rest_joints"], dtype=torch.float64)
        return Skeleton(rest, source=record.get("source", str(self.path)))
