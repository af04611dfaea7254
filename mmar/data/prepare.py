"""Raw motion files -> processed store (``mmar prepare data=<protocol> data.amass_root=<dir>``).

Parallel over processes, one sequence per task, streaming: each worker reads a file once (hashing the
bytes it parses), computes the features and writes them as a *part*; the parent then streams the parts
into the split arrays. Parts make the run resumable (an interrupted run keeps what it finished) and
per-sequence failures are reported in ``report.json`` without stopping the run. A store whose manifest
matches the config and whose sources are unchanged (size, mtime) is left alone: re-running is a no-op.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from mmar.body.skeleton import Skeleton
from mmar.data.amass import SequenceError, load_sequence
from mmar.data.body_model import skeleton_from_model_file
from mmar.data.features import MotionFeatures, compute_features
from mmar.data.sources import ResolvedSource, resolve_source
from mmar.data.store import MANIFEST, STORE_VERSION, MotionStore, StoreError, write_split
from mmar.paths import cache_dir as default_cache_dir
from mmar.utils import atomic_write, plain, stable_hash, write_json

log = logging.getLogger(__name__)
FEATURE_VERSION = 1  # bump when features.py changes what it computes


@dataclass(frozen=True)
class Task:
    split: str
    name: str
    source: str
    part: str


def skeleton_for(data: Mapping[str, Any]) -> Skeleton:
    """The protocol skeleton, or the rest joints of ``data.model_file`` (with ``data.betas``)."""
    if data.get("model_file"):
        return skeleton_from_model_file(data["model_file"], data.get("betas"))
    return Skeleton.smplh_male()


def _stat(path: Path) -> dict[str, int]:
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)  # one process per core; intra-op threads would only contend


def read_amass(
    path: Path, data: bytes, skeleton: Skeleton, tracked: tuple[int, ...]
) -> tuple[MotionFeatures, dict[str, Any]]:
    """The reader of AMASS-format motion files (a source's ``reader`` replaces it)."""
    seq = load_sequence(path, data).at_60fps()
    features = compute_features(seq.poses, seq.trans, skeleton, tracked)
    return features, {"source_fps": seq.source_fps, "stride": seq.stride}


def process(
    task: Task, rest_joints: list, tracked: tuple[int, ...], reader: Any = None
) -> dict[str, Any]:
    """Prepare one sequence into its part file; return its record (or the failure)."""
    import torch

    try:
        path = Path(task.source)
        if not path.is_file():
            raise SequenceError(path, "listed in the split but not found")
        stat = _stat(path)
        data = path.read_bytes()
        skeleton = Skeleton(torch.tensor(rest_joints, dtype=torch.float64))
        features, info = (reader or read_amass)(path, data, skeleton, tracked)
        meta = {
            "name": task.name, **stat, "sha256": hashlib.sha256(data).hexdigest(),
            "frames": len(features), **info,
        }  # fmt: skip
        with atomic_write(task.part) as tmp, open(tmp, "wb") as handle:
            np.savez(handle, meta=np.array(json.dumps(meta)), **features.arrays())
        return {"ok": True, **meta}
    except SequenceError as err:
        return {"ok": False, "name": task.name, "error": err.problem, "file": err.path}
    except Exception as err:  # a batch reports every failure and keeps going
        return {
            "ok": False,
            "name": task.name,
            "error": f"{type(err).__name__}: {err}",
            "file": task.source,
        }


def _read_part_meta(part: Path) -> dict[str, Any] | None:
    try:
        with np.load(part, allow_pickle=False) as npz:
            return json.loads(str(npz["meta"]))
    except Exception:  # a damaged part is simply redone
        return None


def store_path(
    data: Mapping[str, Any], source: ResolvedSource, skeleton: Skeleton, cache: Path
) -> Path:
    key = {
        "name": data["name"], "root": str(source.root), "lists": stable_hash(source.lists.splits),
        "tracked": list(data["tracked_joints"]), "skeleton": skeleton.fingerprint(),
        "features": FEATURE_VERSION,
    }  # fmt: skip
    if source.reader is not None:
        key["reader"] = source.reader.key
    return cache / "stores" / f"{data['name']}-{stable_hash(key, 12)}"


def _is_current(store: Path, source: ResolvedSource) -> bool:
    manifest_path = store / MANIFEST
    if not manifest_path.is_file():
        return False
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("store_version") != STORE_VERSION:
        return False
    for record in manifest["sources"].values():
        path = source.root / record["name"]
        if not path.is_file() or _stat(path) != {k: record[k] for k in ("size", "mtime_ns")}:
            return False
    failed = {f["name"] for f in manifest.get("failures", [])}
    listed = {name for names in source.lists.splits.values() for name in names}
    return listed == set(manifest["sources"]) | failed


def prepare(
    data: Mapping[str, Any],
    cache_dir: str | Path | None = None,
    workers: int | None = None,
    progress: bool = True,
    keep_parts: bool = False,
) -> MotionStore:
    """Prepare (or reuse) the store of a data config; returns the opened store."""
    data = plain(data)
    cache = Path(cache_dir).expanduser().resolve() if cache_dir else default_cache_dir()
    source = resolve_source(data, cache)
    skeleton = skeleton_for(data)
    store = store_path(data, source, skeleton, cache)
    if _is_current(store, source):
        log.info("store %s is up to date", store)
        return MotionStore.open(store)

    tracked = tuple(int(j) for j in data["tracked_joints"])
    tasks, done = [], {}
    for split, names in source.lists.splits.items():
        (store / "parts" / split).mkdir(parents=True, exist_ok=True)
        for name in names:
            src = source.root / name
            part = store / "parts" / split / f"{stable_hash(name)}.npz"
            meta = _read_part_meta(part) if part.is_file() else None
            if meta and src.is_file() and _stat(src) == {k: meta[k] for k in ("size", "mtime_ns")}:
                done[(split, name)] = {"ok": True, **meta}
            else:
                tasks.append(Task(split, name, str(src), str(part)))

    done.update(_run(tasks, skeleton, tracked, workers, progress, source.reader))
    failures = [r for r in done.values() if not r["ok"]]
    _check_found(source, done, store)
    for failure in failures[:SHOWN]:
        log.warning("skipped %s: %s", failure["file"], failure["error"])
    if len(failures) > SHOWN:
        log.warning("... and %d more skipped (%s)", len(failures) - SHOWN, store / "report.json")

    counts, sources = {}, {}
    for split, names in source.lists.splits.items():
        good = [n for n in names if done[(split, n)]["ok"]]
        parts = ((n, _load_part(store / "parts" / split / f"{stable_hash(n)}.npz")) for n in good)
        write_split(store / split, parts, total=sum(done[(split, n)]["frames"] for n in good))
        counts[split] = len(good)
        sources.update({n: {k: v for k, v in done[(split, n)].items() if k != "ok"} for n in good})

    manifest = {
        "store_version": STORE_VERSION, "feature_version": FEATURE_VERSION, "name": data["name"],
        "protocol": source.protocol, "variant": source.lists.variant, "warnings": source.lists.warnings,
        "root": str(source.root), "tracked_joints": list(tracked), "fps": 60,
        "skeleton": {"source": skeleton.source, "rest_joints": skeleton.fingerprint()},
        "counts": counts, "listed": source.lists.counts(),
        "frames": {s: int(np.load(store / s / "offsets.npy")[-1]) for s in counts},
        "sources": sources, "failures": failures,
    }  # fmt: skip
    write_json(store / "report.json", {"failures": failures, "counts": counts})
    write_json(store / MANIFEST, manifest)
    if not keep_parts:
        shutil.rmtree(store / "parts", ignore_errors=True)
    return MotionStore.open(store)


SHOWN = 5  # failures named one by one; the rest are counted (all are in report.json)


def _check_found(source: ResolvedSource, done: Mapping, store: Path) -> None:
    """A split none of whose listed files exists means the root is wrong, not that every file is
    bad: say so once, and leave no store behind."""
    for split, names in source.lists.splits.items():
        missing = [n for n in names if "not found" in str(done[(split, n)].get("error", ""))]
        if names and len(missing) == len(names):
            shutil.rmtree(store, ignore_errors=True)
            first = ", ".join(missing[:3])
            raise StoreError(
                f"{source.root}: none of the {len(names)} files the {split} split lists is there "
                f"(first: {first}); point the data's root (e.g. data.amass_root) at the folder "
                "that holds them"
            )


def _load_part(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files if k != "meta"}


def _run(
    tasks: list[Task], skeleton: Skeleton, tracked, workers: int | None, progress: bool, reader=None
) -> dict:
    """Run the tasks over a process pool, with a progress bar; returns records keyed by (split, name)."""
    results: dict = {}
    if not tasks:
        return results
    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks)))
    rest = skeleton.rest_joints.tolist()
    from rich.progress import Progress

    with Progress(disable=not progress, transient=False) as bar:
        job = bar.add_task("preparing", total=len(tasks))
        if workers == 1:
            _init_worker()
            for task in tasks:
                results[(task.split, task.name)] = process(task, rest, tracked, reader)
                bar.advance(job)
            return results
        context = get_context("spawn")  # fork after torch has started threads can deadlock
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker) as pool:
            futures = {pool.submit(process, task, rest, tracked, reader): task for task in tasks}
            for future in as_completed(futures):
                task = futures[future]
                results[(task.split, task.name)] = future.result()
                bar.advance(job)
    return results


def cli(argv: list[str]) -> int:
    """``mmar prepare [hydra overrides]``, e.g. ``data=amass_s1 data.amass_root=/data/AMASS``."""
    import argparse

    from mmar.config import compose

    parser = argparse.ArgumentParser(
        prog="mmar prepare",
        description="Prepare a data protocol's store in the cache (skipped when it is up to date).",
        epilog="e.g. mmar prepare data=amass_s1 data.amass_root=/data/AMASS data.split_dir=/data/protocols",
    )
    parser.add_argument("overrides", nargs="*", help="Hydra overrides (data=..., data.*=...)")
    cfg = compose("train", parser.parse_args(argv).overrides)
    store = prepare(cfg.data, cfg.paths.cache_dir, cfg.prepare.workers, progress=True)
    m = store.manifest
    print(f"store: {store.path}")
    for split, count in m["counts"].items():
        print(
            f"  {split}: {count} sequences, {m['frames'][split]} frames (listed {m['listed'][split]})"
        )
    if m["failures"]:
        print(f"  {len(m['failures'])} sequences failed; see {store.path / 'report.json'}")
    return 0
