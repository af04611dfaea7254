"""Evaluation time per 1000 test frames with the mean-pose predictor, online and offline.

The predictor costs nothing here, so the figure is the protocol's own overhead (windows, FK of both
bodies, conversions, metrics): what every method pays on top of its network.
"""

from __future__ import annotations

import argparse
import time

import torch


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "overrides", nargs="*", help="Hydra overrides of the data (default: the synthetic set)"
    )
    parser.add_argument(
        "--protocols", nargs="+", choices=["online", "offline"], default=["online", "offline"]
    )
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="torch intra-op thread counts"
    )


def _timed(evaluator, split) -> tuple[float, float]:
    """Wall and CPU seconds of one evaluation (CPU time is steadier on a shared machine)."""
    cpu = time.process_time()
    wall = evaluator.evaluate(split).seconds
    return wall, time.process_time() - cpu


def run(args: argparse.Namespace) -> dict:
    from mmar.config import compose
    from mmar.data.prepare import prepare
    from mmar.eval.baselines import MeanPosePredictor
    from mmar.eval.evaluate import Evaluator

    cfg = compose("train", args.overrides)
    store = prepare(cfg.data, cfg.paths.cache_dir, cfg.prepare.workers, progress=False)
    started = time.perf_counter()
    predictor = MeanPosePredictor.from_split(store.split("train"))
    fit_seconds = time.perf_counter() - started
    test = store.split("test")
    runs = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for protocol in args.protocols:
            evaluator = Evaluator(
                predictor, protocol=protocol, window=cfg.data.window, fps=cfg.data.fps
            )
            wall, cpu = min(_timed(evaluator, test) for _ in range(args.repeats))
            runs.append({
                "threads": threads, "protocol": protocol, "seconds": wall, "cpu_seconds": cpu,
                "ms_per_1000_frames": 1000 * wall / (test.num_frames / 1000),
            })  # fmt: skip
    return {
        "data": store.manifest["name"], "test_sequences": len(test), "test_frames": test.num_frames,
        "mean_pose_fit_seconds": fit_seconds, "runs": runs,
    }  # fmt: skip
