"""The processed store: one folder per protocol split, memory-mappable, with a manifest.

Layout of a store directory::

    manifest.json            what was prepared: config, skeleton, sources (size, mtime, sha256), counts
    report.json              per-sequence failures of the last preparation
    <split>/<field>.npy      every sequence of the split concatenated along frames (float32)
    <split>/offsets.npy      [n_sequences + 1] int64 frame offsets
    <split>/names.json       AMASS-relative path of each sequence

Plain ``.npy`` files load with ``allow_pickle=False`` and ``mmap_mode="r"``: DataLoader workers map the
same pages from the OS cache instead of each holding a copy, and opening a split costs no reading.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from mmar.body import Skeleton
from mmar.data.features import MotionFeatures
from mmar.utils import atomic_write, write_json

MANIFEST = "manifest.json"
STORE_VERSION = 1


class StoreError(RuntimeError):
    """A store that is missing, incomplete or from another version."""


def write_split(
    split_dir: Path, parts: Iterable[tuple[str, dict[str, np.ndarray]]], total: int
) -> None:
    """Stream sequences (name, field arrays) into the split's concatenated arrays.

    Only one sequence is in memory at a time: each output is a ``.npy`` header for the final size
    (``total`` frames) followed by the sequences' bytes appended in order, then renamed into
    position when complete. Plain appends, not a writable memory map: the map's dirty pages would
    count as this process's resident memory and grow with the dataset.
    """
    split_dir.mkdir(parents=True, exist_ok=True)
    names, offsets, outputs, tmp_paths = [], [0], {}, {}
    try:
        for name, arrays in parts:
            length = len(next(iter(arrays.values())))
            for key, value in arrays.items():
                if key not in outputs:
                    tmp_paths[key] = split_dir / f".{key}.npy.partial"
                    outputs[key] = _open_npy(tmp_paths[key], (total, *value.shape[1:]))
                outputs[key].write(np.ascontiguousarray(value, dtype=np.float32).tobytes())
            names.append(name)
            offsets.append(offsets[-1] + length)
        if offsets[-1] != total:
            raise StoreError(f"{split_dir}: expected {total} frames, wrote {offsets[-1]}")
        for out in outputs.values():
            out.close()
        for key, tmp in tmp_paths.items():
            tmp.replace(split_dir / f"{key}.npy")
        with atomic_write(split_dir / "offsets.npy") as tmp:
            np.save(tmp, np.asarray(offsets, dtype=np.int64))
        write_json(split_dir / "names.json", names)
    finally:
        for out in outputs.values():
            out.close()
        for tmp in tmp_paths.values():
            tmp.unlink(missing_ok=True)


def _open_npy(path: Path, shape: tuple[int, ...]):
    """A float32 ``.npy`` file of ``shape`` opened after its header, for the data to be appended."""
    out = open(path, "wb")  # closed by write_split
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
            if f.stem != "offsets"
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
        manifest_path = path / MANIFEST
        if not manifest_path.is_file():
            raise StoreError(
                f"{path}: not a prepared store (no {MANIFEST}); run `mmar prepare` first"
            )
        manifest = json.loads(manifest_path.read_text())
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
