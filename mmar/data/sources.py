"""Where a data config's raw files come from: AMASS on disk, BVH mocap, or a set mmar writes itself.

Every source ends as AMASS-format npz files under a root plus split lists of root-relative paths,
so preparation has a single code path for real and generated motion. The device sources (``gorp``,
``gorp_sim``: :mod:`mmar.data.gorp`) end as device recordings with the reader that calibrates them.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mmar.data.amass import SequenceError
from mmar.data.protocols import (
    ProtocolError,
    SplitLists,
    read_list,
    read_protocol,
    validate_splits,
)
from mmar.utils import atomic_write, inside, stable_hash, write_json

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ResolvedSource:
    """Files under ``root`` named by ``lists``; ``reader`` turns one into features (None: an AMASS
    motion file; device sources give a :class:`mmar.data.calibration.DeviceReader`).

    ``failures``: the files the source itself could not turn into listed ones (a BVH clip that
    does not import, a sequence ``gorp_sim`` could not simulate), one entry per file shaped like
    preparation's own (``ok``, ``name``, ``file``, ``error``, and the ``stage`` that failed), for
    ``report.json``; they are in no split."""

    root: Path
    lists: SplitLists
    protocol: str
    reader: Any = None
    failures: tuple[dict[str, Any], ...] = ()


def source_failure(name: str, path: str | Path, err: Exception, stage: str) -> dict[str, Any]:
    """One file a source skipped, as a ``report.json`` entry (a :class:`SequenceError`'s problem,
    else the exception's type and message)."""
    problem = err.problem if isinstance(err, SequenceError) else f"{type(err).__name__}: {err}"
    return {"ok": False, "name": name, "file": str(path), "error": problem, "stage": stage}


def data_dir(data: Mapping[str, Any], key: str, what: str) -> Path:
    """The folder ``data[key]``, resolved; a clear error when it is not set (``what`` it should
    hold) or does not exist."""
    if not data.get(key):
        raise ProtocolError(f"data.{key} is not set: {what}")
    folder = Path(data[key]).expanduser().resolve()
    if not folder.is_dir():
        raise ProtocolError(f"data.{key}={folder}: no such directory")
    return folder


def _amass(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    where = "point it at the unpacked AMASS 'SMPL+H G' folder (the one holding CMU, "
    root = data_dir(data, "amass_root", where + "BioMotionLab_NTroje, MPI_HDM05, ...)")
    return ResolvedSource(
        root, read_protocol(data.get("split_dir"), data["protocol"]), data["protocol"]
    )


def folder_lists(root: Path, split_dir: str | Path | None = None) -> SplitLists:
    """``train.txt`` / ``test.txt`` of root-relative paths in ``split_dir`` (default ``<root>/splits``)."""
    folder = Path(split_dir).expanduser() if split_dir else root / "splits"
    lists = {
        split: read_list(folder / f"{split}.txt", subsets=None, root=root)
        for split in ("train", "test")
    }
    return validate_splits(SplitLists(lists), {}, str(folder))


def _folder(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    """Any folder of AMASS-format npz files with its own split lists (a user's own captures)."""
    root = data_dir(data, "root", "the folder of AMASS-format .npz files")
    return ResolvedSource(
        root, folder_lists(root, data.get("split_dir")), data.get("protocol", "folder")
    )


def _synthetic(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    from dataclasses import asdict

    from mmar.data.synthetic import GENERATOR_VERSION, SyntheticConfig, write_synthetic_amass

    config = SyntheticConfig(**dict(data["synthetic"]))
    key = {"config": asdict(config), "generator": GENERATOR_VERSION}
    root = cache / "raw" / f"synthetic-{stable_hash(key, 10)}"
    write_synthetic_amass(root, config)
    return ResolvedSource(root, folder_lists(root), "synthetic")


BVH_SUBSET = "CMU_bvh"  # the imported clips' folder under the root, in place of an AMASS subset


def _cmu(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    """The BVH clips under ``data.bvh_dir`` (recursive) imported onto SMPL and split by clip.

    The import goes to ``raw/bvh-<hash>``, keyed on every file's name, size and mtime and on the
    import options, so an unchanged folder is imported once. A clip that cannot be imported is
    logged with its file and reason, left out and returned in the source's ``failures``. ``<root>/splits`` records the lists returned;
    configs differing only in their split share a root, so the lists come from memory, not disk.
    """
    from mmar.data import bvh

    folder = data_dir(data, "bvh_dir", "a folder of BVH files (../shared/mocap/cmu)")
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() == ".bvh" and p.is_file())
    if not files:
        raise ProtocolError(f"data.bvh_dir={folder}: no .bvh files (searched recursively)")
    joint_map = data.get("joint_map")
    options = {
        "fps": data.get("bvh_fps"),
        "joint_map": dict(bvh.read_joint_map(joint_map) if joint_map else bvh.CMU_MAP),
        "scale": float(data.get("bvh_scale", bvh.CMU_UNIT_M)),
        "calibration": data.get("bvh_calibration", 0),
        "floor": bool(data.get("floor", True)),
    }
    stats = [(p.relative_to(folder).as_posix(), *_stat(p)) for p in files]
    key = {"files": stats, "options": options, "version": bvh.IMPORT_VERSION}
    root = cache / "raw" / f"bvh-{stable_hash(key, 10)}"
    clips, failures = _import_clips(folder, files, root, options)
    splits = {
        split: [f"{BVH_SUBSET}/{name}_poses.npz" for name in sorted(clips) if name in chosen]
        for split, chosen in _split_clips(sorted(clips), data, folder).items()
    }
    for split, names in splits.items():
        path, text = root / "splits" / f"{split}.txt", "".join(f"{n}\n" for n in names)
        if not path.is_file() or path.read_text() != text:
            with atomic_write(path) as tmp:
                tmp.write_text(text)
    lists = validate_splits(SplitLists(splits), {}, str(root))
    return ResolvedSource(root, lists, "cmu", failures=tuple(failures))


def _stat(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def _import_clips(
    folder: Path, files: list[Path], root: Path, options: dict[str, Any]
) -> tuple[dict[str, str], list[dict[str, Any]]]:
    """Import the clips not yet imported; ``{clip name: BVH file}`` of those in ``root``, and a
    :func:`source_failure` entry per file left out (for ``report.json``).

    ``root/import.json`` remembers the clips whose content could not be imported, so a re-run
    neither imports nor parses anything; their failures are logged and returned on every run.
    Every output stays under ``root`` (:func:`mmar.utils.inside`).
    """
    from mmar.data import bvh

    record_path = root / "import.json"
    previous = json.loads(record_path.read_text()) if record_path.is_file() else {}
    known = previous.get("failures", {})
    clips: dict[str, str] = {}
    owner: dict[str, str] = {}
    failures: dict[str, str] = {}
    reported: list[dict[str, Any]] = []
    for path in files:
        rel, name = path.relative_to(folder).as_posix(), path.stem
        try:
            if name in owner:
                raise SequenceError(path, f"clip name {name!r} taken by {owner[name]}: rename one")
            owner[name] = rel
            if rel in known:
                raise SequenceError(path, known[rel])
            out = inside(root, f"{BVH_SUBSET}/{name}_poses.npz", f"BVH clip {path}")
            if not out.is_file():
                bvh.import_bvh(path, out, **options)
        except SequenceError as err:  # the file's content: the same on every run
            failures[rel] = err.problem
            reported.append(source_failure(rel, path, err, "bvh import"))
            log.warning("skipped %s: %s", path, err.problem)
            continue
        except Exception as err:  # e.g. unreadable now: retried on the next run
            reported.append(source_failure(rel, path, err, "bvh import"))
            log.warning("skipped %s: %s: %s", path, type(err).__name__, err)
            continue
        clips[name] = rel
    record = {"bvh_dir": str(folder), "clips": clips, "failures": failures, **options}
    if record != previous:
        log.info("imported %d of %d BVH clips of %s into %s", len(clips), len(files), folder, root)
        write_json(record_path, record)
    return clips, reported


def _split_clips(names: list[str], data: Mapping[str, Any], folder: Path) -> dict[str, set[str]]:
    """``data.test_clips``, else the ``test_fraction`` of clips whose names hash lowest.

    Hashing the name makes a clip's split independent of the folder, the order and the other
    clips' presence (up to the count); at least one clip lands on each side.
    """
    if len(names) < 2:
        raise ProtocolError(
            f"data.bvh_dir={folder}: {len(names)} clip(s) imported; a protocol needs two or more "
            f"(one to train on, one to test)"
        )
    if data.get("test_clips") is not None:
        numbers = [name for name in data["test_clips"] if not isinstance(name, str)]
        if numbers:
            raise ProtocolError(
                f"data.test_clips: {numbers[0]!r} is not a clip name; YAML and Hydra read 16_27 as "
                f"the number 1627, so quote the names: data.test_clips='[\"16_27\"]'"
            )
        test = set(data["test_clips"])
        unknown = sorted(test - set(names))
        if unknown:
            raise ProtocolError(
                f"data.test_clips: {unknown} not among the imported clips ({', '.join(names)})"
            )
        if not test or test == set(names):
            raise ProtocolError("data.test_clips must leave at least one clip on each side")
    else:
        fraction = float(data.get("test_fraction", 0.3))
        if not 0 < fraction < 1:
            raise ProtocolError(f"data.test_fraction={fraction}: must be between 0 and 1")
        count = min(len(names) - 1, max(1, round(fraction * len(names))))
        ranked = sorted(names, key=lambda n: hashlib.sha256(n.encode()).hexdigest())
        test = set(ranked[:count])
    return {"train": set(names) - test, "test": test}


def _gorp(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    from mmar.data.gorp import gorp_source

    return gorp_source(data, cache)


def _gorp_sim(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    from mmar.data.gorp import gorp_sim_source

    return gorp_sim_source(data, cache)


SOURCES = {
    "amass": _amass, "folder": _folder, "synthetic": _synthetic, "cmu": _cmu,
    "gorp": _gorp, "gorp_sim": _gorp_sim,
}  # fmt: skip


def resolve_source(data: Mapping[str, Any], cache: Path) -> ResolvedSource:
    kind = data.get("source", "amass")
    if kind not in SOURCES:
        raise ProtocolError(f"data.source={kind!r} unknown; known: {', '.join(SOURCES)}")
    return SOURCES[kind](data, cache)
