"""Where a data config's raw files come from: AMASS on disk, or a set mmar writes itself.

Every source ends as AMASS-format npz files under a root plus split lists of root-relative paths,
so preparation has a single code path for real and generated motion.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mmar.data.protocols import (
    ProtocolError,
    SplitLists,
    read_list,
    read_protocol,
    validate_splits,
)
from mmar.utils import stable_hash


@dataclass(frozen=True)
class ResolvedSource:
    root: Path
    lists: SplitLists
    protocol: str


def _amass(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    root = data.get("amass_root")
    if not root:
        raise ProtocolError(
            f"data.amass_root is not set: point it at the unpacked AMASS 'SMPL+H G' folder "
            f"(the one holding {', '.join(['CMU', 'BioMotionLab_NTroje', 'MPI_HDM05'])}, ...)"
        )
    root = Path(root).expanduser().resolve()
    if not root.is_dir():
        raise ProtocolError(f"data.amass_root={root}: no such directory")
    return ResolvedSource(
        root, read_protocol(data.get("split_dir"), data["protocol"]), data["protocol"]
    )


def folder_lists(root: Path, split_dir: str | Path | None = None) -> SplitLists:
    """``train.txt`` / ``test.txt`` of root-relative paths in ``split_dir`` (default ``<root>/splits``)."""
    folder = Path(split_dir).expanduser() if split_dir else root / "splits"
    lists = {split: read_list(folder / f"{split}.txt", subsets=None) for split in ("train", "test")}
    return validate_splits(SplitLists(lists), {}, str(folder))


def _folder(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    """Any folder of AMASS-format npz files with its own split lists (a user's own captures)."""
    if not data.get("root"):
        raise ProtocolError("data.root is not set: the folder of AMASS-format .npz files")
    root = Path(data["root"]).expanduser().resolve()
    if not root.is_dir():
        raise ProtocolError(f"data.root={root}: no such directory")
    return ResolvedSource(
        root, folder_lists(root, data.get("split_dir")), data.get("protocol", "folder")
    )


def _synthetic(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    from mmar.data.synthetic import SyntheticConfig, write_synthetic_amass

    config = SyntheticConfig(**dict(data["synthetic"]))
    root = cache / "raw" / f"synthetic-{stable_hash(dict(data['synthetic']), 10)}"
    write_synthetic_amass(root, config)
    return ResolvedSource(root, folder_lists(root), "synthetic")


SOURCES = {"amass": _amass, "folder": _folder, "synthetic": _synthetic}


def resolve_source(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    kind = data.get("source", "amass")
    if kind not in SOURCES:
        raise ProtocolError(f"data.source={kind!r} unknown; known: {', '.join(SOURCES)}")
    return SOURCES[kind](data, cache)
