"""Raw motion files -> processed store (``mmar prepare data=<protocol> data.amass_root=<dir>``).

Parallel over processes, one sequence per task, streaming: each worker reads a file once (hashing the
bytes it parses), computes the features and writes them as a *part*; the parent then streams the parts
into the split arrays. Parts make the run resumable (an interrupted run keeps what it finished) and
per-sequence failures are reported in ``report.json`` without stopping the run, a worker that dies
(killed, out of memory) included: the file it was preparing is the failure. A store whose manifest
matches the config, whose listed files are unchanged (size, mtime; the failed ones too, so a repaired
file is picked up) and whose own files are as written is left alone: re-running is a no-op. A
damaged store file or manifest is named in a warning, moved aside and the store prepared again.

Jobs preparing the same store take turns (an advisory lock beside it, as the stage cache does):
the second one waits and reuses the finished store; a complete store in a read-only cache is
reused without the lock. A sequence listed in two splits, under two names of one file or as two
files of the same content, is refused: it would leak the test set into training.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import os
import shutil
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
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
from mmar.data.store import (
    MANIFEST,
    STORE_VERSION,
    MotionStore,
    StoreError,
    file_record,
    locked_file,
    move_aside,
    read_manifest,
    store_damage,
    write_split,
)
from mmar.paths import cache_dir as default_cache_dir
from mmar.utils import atomic_write, plain, safe_stem, stable_hash, write_json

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
    return file_record(path)


def _stat_or_none(path: Path) -> dict[str, int] | None:
    """A listed file's size and mtime, None where it is not there (a failure's record)."""
    try:
        return _stat(path) if path.is_file() else None
    except OSError:
        return None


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
        return _failure(task, err.problem, err.path)
    except Exception as err:  # a batch reports every failure and keeps going
        return _failure(task, f"{type(err).__name__}: {err}")


def _failure(task: Task, problem: str, file: Any = None) -> dict[str, Any]:
    """A failed sequence's record; its file's size and mtime, so that a repaired file is seen."""
    return {
        "ok": False, "name": task.name, "split": task.split, "error": problem,
        "file": str(file or task.source), "stat": _stat_or_none(Path(task.source)),
    }  # fmt: skip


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
    # the name is the user's: made a safe file name, it cannot lead out of the cache
    return cache / "stores" / f"{safe_stem(str(data['name']))}-{stable_hash(key, 12)}"


def _freshness(store: Path, source: ResolvedSource) -> tuple[bool, list[tuple[Path, str]]]:
    """Whether the store is current, and its damaged files (each with its problem).

    Current: a readable manifest of this store version whose every listed file is unchanged —
    those prepared and those that failed (a repaired file is prepared again) — and whose own files
    are as written (:func:`mmar.data.store.store_damage`). Reads only: nothing is moved here.
    """
    if not (store / MANIFEST).is_file():
        return False, []
    try:
        manifest = read_manifest(store)
    except StoreError as err:
        return False, [(store / MANIFEST, str(err).split(": ", 1)[-1])]
    if manifest.get("store_version") != STORE_VERSION:
        return False, []
    damage = store_damage(store, manifest)
    if damage:
        return False, damage
    try:
        for record in manifest["sources"].values():
            path = source.root / record["name"]
            if not path.is_file() or _stat(path) != {k: record[k] for k in ("size", "mtime_ns")}:
                return False, []
        for failure in manifest.get("failures", []):
            now = _stat_or_none(source.root / failure["name"])
            if "stat" in failure:
                changed = failure["stat"] != now
            else:  # recorded before failures had stats: only a file still missing is unchanged
                changed = now is not None
            if changed:
                return False, []
        failed = {f["name"] for f in manifest.get("failures", [])}
        listed = {name for names in source.lists.splits.values() for name in names}
        return listed == set(manifest["sources"]) | failed, []
    except (AttributeError, KeyError, TypeError) as err:
        return False, [(store / MANIFEST, f"not a complete manifest ({type(err).__name__}: {err})")]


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
    # One job at a time writes raw sources (a synthetic set, imported BVH clips): a second one
    # rewriting the same files would change the mtimes the first one's store records.
    with locked_file(cache / "stores" / ".sources.lock", "the data sources", lambda: True):
        source = resolve_source(data, cache)
    skeleton = skeleton_for(data)
    store = store_path(data, source, skeleton, cache)
    _refuse_aliases(source)

    def current() -> bool:
        return _freshness(store, source)[0]

    if current():  # a complete store is never rewritten in place: no lock needed to read it
        return _reuse(store, source)
    with locked_file(store.with_name(store.name + ".lock"), f"store {store.name}", current):
        fresh, damage = _freshness(store, source)
        if fresh:  # another job prepared it while this one waited
            return _reuse(store, source)
        for path, problem in damage:
            move_aside(path, problem, f"store {store.name} will be prepared again")
        return _prepare(data, source, skeleton, store, workers, progress, keep_parts)


def _reuse(store: Path, source: ResolvedSource) -> MotionStore:
    log.info("store %s is up to date", store)
    opened = MotionStore.open(store)
    kept = opened.manifest["sources"]
    lists = source.lists.splits.items()
    _refuse_same_content(
        source, {(s, n): kept[n] for s, names in lists for n in names if n in kept}
    )
    return opened


def _prepare(data, source, skeleton, store, workers, progress, keep_parts) -> MotionStore:
    """Prepare the store (its lock held: no other writer is at work, so what a killed one left
    half-written, its temporary files, goes)."""
    for stale in [*store.glob(".*.tmp*"), *store.glob("*/.*.tmp*")]:
        stale.unlink(missing_ok=True)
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
    _refuse_same_content(source, {k: r for k, r in done.items() if r["ok"]})
    for failure in failures[:SHOWN]:
        log.warning("skipped %s: %s", failure["file"], failure["error"])
    if len(failures) > SHOWN:
        log.warning("... and %d more skipped (%s)", len(failures) - SHOWN, store / "report.json")

    counts, sources, files = {}, {}, {}
    for split, names in source.lists.splits.items():
        good = [n for n in names if done[(split, n)]["ok"]]
        parts = ((n, _load_part(store / "parts" / split / f"{stable_hash(n)}.npz")) for n in good)
        written = write_split(
            store / split, parts, total=sum(done[(split, n)]["frames"] for n in good)
        )
        files.update({f"{split}/{name}": record for name, record in written.items()})
        counts[split] = len(good)
        sources.update({n: {k: v for k, v in done[(split, n)].items() if k != "ok"} for n in good})
        if len(good) < len(names):
            lost = len(names) - len(good)
            log.warning("%s split: kept %d of its %d listed sequences, %d failed (%s)",
                        split, len(good), len(names), lost, store / "report.json")  # fmt: skip

    listed = source.lists.counts()
    failed = {split: listed[split] - counts[split] for split in listed}
    manifest = {
        "store_version": STORE_VERSION, "feature_version": FEATURE_VERSION, "name": data["name"],
        "protocol": source.protocol, "variant": source.lists.variant, "warnings": source.lists.warnings,
        "root": str(source.root), "tracked_joints": list(tracked), "fps": 60,
        "skeleton": {"source": skeleton.source, "rest_joints": skeleton.fingerprint()},
        "counts": counts, "listed": listed, "failed": failed,
        "frames": {s: int(np.load(store / s / "offsets.npy")[-1]) for s in counts},
        "sources": sources, "failures": failures, "files": files,
    }  # fmt: skip
    # the source's own failures (a BVH clip that did not import) are named in the report only:
    # they are not listed files, which the manifest's failures are checked against
    report = {
        "failures": [*source.failures, *failures], "counts": counts, "listed": listed,
        "failed": failed,
    }  # fmt: skip
    write_json(store / "report.json", report)
    write_json(store / MANIFEST, manifest)
    if not keep_parts:
        shutil.rmtree(store / "parts", ignore_errors=True)
    return MotionStore.open(store)


def _refuse_aliases(source: ResolvedSource) -> None:
    """Two splits naming one file (``CMU/s1/x.npz`` and ``CMU/./s1/x.npz``, or a link to it)."""
    seen: dict[str, tuple[str, str]] = {}
    for split, names in source.lists.splits.items():
        for name in names:
            path = os.path.realpath(source.root / name)
            other = seen.setdefault(path, (split, name))
            if other[0] != split:
                raise StoreError(
                    f"{source.root}: {other[0]} entry {other[1]!r} and {split} entry {name!r} "
                    f"are the same file ({path}): a sequence in two splits leaks the test set "
                    "into training; remove it from one split list"
                )


def _refuse_same_content(source: ResolvedSource, records: Mapping) -> None:
    """Two splits holding files of the same bytes (the same SHA-256): the same leak."""
    seen: dict[str, tuple[str, str]] = {}
    for (split, name), record in records.items():
        other = seen.setdefault(record["sha256"], (split, name))
        if other[0] != split:
            raise StoreError(
                f"{source.root}: {other[0]} entry {other[1]!r} and {split} entry {name!r} have "
                f"the same content (SHA-256 {record['sha256'][:16]}…): a sequence in two splits "
                "leaks the test set into training; remove it from one split list"
            )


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
        if workers == 1:  # in this process: its thread count is the training's, restored after
            import torch

            threads = torch.get_num_threads()
            _init_worker()
            try:
                for task in tasks:
                    results[(task.split, task.name)] = process(task, rest, tracked, reader)
                    bar.advance(job)
            finally:
                torch.set_num_threads(threads)
            return results
        _run_pools(tasks, workers, (rest, tracked, reader), results, lambda: bar.advance(job))
    return results


KILLED = "the worker preparing it died (killed, e.g. out of memory, or crashed)"


def _run_pools(
    tasks: list[Task], workers: int, args: tuple, results: dict, advance: Callable
) -> None:
    """Run ``tasks`` over pools until each has a record: a worker that dies breaks its pool, and
    the tasks in flight then are run again one at a time, so the one that kills its worker is
    the one reported (:data:`KILLED`); the rest go on in a new pool."""
    todo = tasks
    while todo:
        broken = _run_pool(todo, workers, args, results, advance)
        if len(broken) == 1:
            results[(broken[0].split, broken[0].name)] = _failure(broken[0], KILLED)
            advance()
        elif broken:
            _run_pools(broken, 1, args, results, advance)
        todo = [t for t in todo if (t.split, t.name) not in results]


def _run_pool(
    tasks: list[Task], workers: int, args: tuple, results: dict, advance: Callable
) -> list[Task]:
    """Run ``tasks`` in one pool, at most ``workers`` of them submitted at a time (so those in
    flight are known); returns the ones in flight when a worker died ([] if none did)."""
    context = get_context("spawn")  # fork after torch has started threads can deadlock
    queue = iter(tasks)
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker) as pool:
        running = {}
        while True:
            try:
                for task in itertools.islice(queue, workers - len(running)):
                    running[pool.submit(process, task, *args)] = task
            except BrokenProcessPool:  # an idle worker died: the task not submitted is redone
                pass
            if not running:
                return []
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            if any(isinstance(f.exception(), BrokenProcessPool) for f in finished):
                finished = wait(running).done  # a broken pool ends every future at once
            broken = []
            for future in finished:
                task = running.pop(future)
                try:
                    results[(task.split, task.name)] = future.result()
                except BrokenProcessPool:
                    broken.append(task)
                    continue
                advance()
            if broken:
                return broken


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
