"""Preparation throughput (frames/s) and peak memory on the synthetic set, at several sizes.

Peak memory is measured per size in a fresh process (the parent streams the sequences into the
store's files; workers hold one sequence each): flat figures mean memory does not grow with the data.
A second figure shows that DataLoader workers map the store instead of copying it: their private
memory after reading every training window stays far below the size of the store.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from mmar.bench import peak_rss_mb


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--subjects", type=int, nargs="+", default=[8, 32, 128], help="dataset sizes"
    )
    parser.add_argument("--takes", type=int, default=8, help="takes per subject")
    parser.add_argument("--workers", type=int, default=2)


def _private_mb(pid: int) -> float:
    fields = Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
    return sum(int(line.split()[1]) for line in fields if line.startswith("Private_")) / 1024


def _children() -> list[int]:
    import os

    pid = os.getpid()
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _loader_private_memory(store) -> dict:
    """Iterate every training window with two workers; report their private memory vs store size."""
    from mmar.data.datamodule import MotionDataModule

    dm = MotionDataModule(store, batch_size=512, num_workers=2, windows_per_sequence=50)
    store_mb = sum(f.stat().st_size for f in (store.path / "train").glob("*.npy")) / 2**20
    loader = dm.train_dataloader()
    worker_mb = []
    for i, _ in enumerate(loader):
        if i == 0:
            baseline = {pid: _private_mb(pid) for pid in _children()}
    worker_mb = [_private_mb(pid) - baseline.get(pid, 0.0) for pid in _children()]
    return {"train_store_mb": store_mb, "worker_private_growth_mb": worker_mb, "batches": i + 1}


def _data(subjects: int, takes: int) -> dict:
    return {
        "name": "synthetic", "source": "synthetic", "protocol": "synthetic",
        "tracked_joints": [15, 20, 21],
        "synthetic": {"subjects": subjects, "takes_per_subject": takes, "seed": 1},
    }  # fmt: skip


def _generate(data: dict, tmp: str) -> None:
    from mmar.data.sources import resolve_source

    resolve_source(data, Path(tmp))  # the raw set first: generation is not preparation


def _prepare(data: dict, workers: int, tmp: str) -> dict:
    from mmar.data.prepare import prepare

    start = time.perf_counter()
    store = prepare(data, tmp, workers=workers, progress=False)
    seconds = time.perf_counter() - start
    frames = sum(store.manifest["frames"].values())
    return {
        "sequences": sum(store.manifest["counts"].values()), "frames_60fps": frames,
        "seconds": seconds, "frames_per_second": frames / seconds, **peak_rss_mb(),
        "store": str(store.path),
    }  # fmt: skip


def _in_fresh_process(fn, *args):
    """``fn(*args)`` in a new process: each size's peak memory is its own, not this process's."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def run(args: argparse.Namespace) -> dict:
    from mmar.data.store import MotionStore

    runs = []
    for subjects in args.subjects:
        with tempfile.TemporaryDirectory() as tmp:
            data = _data(subjects, args.takes)
            _in_fresh_process(_generate, data, tmp)
            runs.append(_in_fresh_process(_prepare, data, args.workers, tmp))
            store = Path(runs[-1].pop("store"))
            if subjects == args.subjects[-1]:
                sharing = _loader_private_memory(MotionStore.open(store))
    return {"workers": args.workers, "runs": runs, "loader_memory_mapping": sharing}
