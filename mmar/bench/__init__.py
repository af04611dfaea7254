"""``mmar bench <name>``: measured speed and memory, written as JSON into ``results/bench/``.

Speed targets are checked here, never with timed assertions in tests. Each benchmark is a module of
this package with a ``run(args) -> dict`` function and an ``add_arguments(parser)`` function.

Every record carries ``reference``: the fixed workload of :mod:`mmar.bench.reference`, measured in
the same run, so figures taken on a shared or different machine can be read against what that
machine gave a plain Transformer at the time; :func:`efficiency` puts a benchmark's achieved
GFLOP/s beside it.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from mmar.paths import RESULTS_DIR
from mmar.utils import write_json

BENCHMARKS = {
    "reference": "mmar.bench.reference",
    "prepare": "mmar.bench.prepare",
    "evaluate": "mmar.bench.evaluate",
    "tokenizer": "mmar.bench.tokenizer",
    "generator": "mmar.bench.generator",
    "sage": "mmar.bench.sage",
    "motion": "mmar.bench.motion",
    "stream": "mmar.bench.stream",
    "accuracy": "mmar.bench.accuracy",
    "training": "mmar.bench.training",
}


# The CPU features that decide which precision runs fast (docs/speed.md).
SPEED_FLAGS = ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_int8")


def machine() -> dict:
    from mmar.allocator import retaining
    from mmar.models.precision import cpu_flags, cpuinfo

    return {
        "python": platform.python_version(), "torch": torch.__version__, "platform": platform.platform(),
        "cpu_model": cpuinfo("model name") or platform.processor(), "cpus": os.cpu_count(),
        "cpu_speed_flags": [f for f in SPEED_FLAGS if f in cpu_flags()],
        "torch_threads": torch.get_num_threads(), "retains_freed_memory": retaining(),
        "device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
    }  # fmt: skip


@functools.cache
def reference_figures(device: str = "cpu") -> dict:
    """:func:`mmar.bench.reference.measure`, once per process and device."""
    from mmar.bench.reference import measure

    return measure(device)


def efficiency(
    flops_per_window: float, windows_per_second: float, precision: str = "fp32", device="cpu"
) -> dict[str, float | str]:
    """Achieved GFLOP/s and their ratio to the reference's in the same precision (int8, which the
    reference does not run, is set against float32: the precision it replaces)."""
    against = "bf16" if precision == "bf16" else "fp32"
    reference = reference_figures(str(device))[against]["gflops_per_second"]
    achieved = flops_per_window * windows_per_second / 1e9
    return {
        "achieved_gflops_per_second": achieved,
        "reference_gflops_per_second": reference,
        "reference_precision": against,
        "efficiency": achieved / reference,
    }


def interleaved(figures: dict, seconds: dict[str, float], device="cpu") -> dict:
    """:func:`efficiency`'s ``figures`` with the reference's GFLOP/s and the efficiency against it
    where ``seconds`` (:func:`mmar.bench.measure.interleaved_seconds`) timed the reference's call
    in the same precision in the same rotation (:func:`mmar.bench.reference.calls`): on a shared
    machine the steadier ratio, so issue 18's bounds are checked on it."""
    from mmar.bench.reference import BATCH

    spent = seconds.get(f"reference_{figures['reference_precision']}")
    if spent is None:
        return figures
    reference = BATCH * reference_figures(str(device))["flops_per_window"] / spent / 1e9
    return {
        **figures, "reference_gflops_per_second_interleaved": reference,
        "efficiency_interleaved": figures["achieved_gflops_per_second"] / reference,
    }  # fmt: skip


def peak_rss_mb() -> dict[str, float]:
    """Peak resident memory of this process and of the largest child so far (Linux ru_maxrss is KiB)."""
    import resource

    return {
        "self_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "child_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mmar bench", description=__doc__)
    sub = parser.add_subparsers(dest="name", required=True)
    for name, module in BENCHMARKS.items():
        mod = importlib.import_module(module)
        mod.add_arguments(sub.add_parser(name, help=(mod.__doc__ or "").strip().splitlines()[0]))
    for p in sub.choices.values():
        p.add_argument(
            "--out", type=Path, default=RESULTS_DIR / "bench", help="folder for the JSON"
        )
    args = parser.parse_args(argv)
    started = time.time()
    device = str(getattr(args, "device", "cpu"))
    reference_figures(device)  # before the benchmark, on an idle process
    result = importlib.import_module(BENCHMARKS[args.name]).run(args)
    record = {
        "benchmark": args.name, "machine": machine(), "started": started,
        "reference": reference_figures(device), **result,
    }  # fmt: skip
    path = args.out / f"{args.name}.json"
    write_json(path, record)
    json.dump(result, sys.stdout, indent=1, default=str)
    print(f"\nwritten: {path}")
    return 0 if result.get("ok", True) else 1  # a benchmark that checks a target reports a miss
