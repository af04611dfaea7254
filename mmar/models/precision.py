"""Which arithmetic MAN's fast path uses: ``precision = auto | fp32 | bf16 | int8`` (docs/speed.md).

``auto`` picks between float32 and bfloat16 only: int8 changes the numbers more than rounding does
(docs/speed.md has its deviations), so it is never chosen for the user. On a CPU without bf16 dot
products (no ``avx512_bf16`` / ``amx_bf16`` flag) it is float32 without measuring; otherwise it
times MAN's fast blocks at batch 1 and 64 in both precisions once and keeps bf16 only where it wins
at both (the choice is for every batch a model will see), then caches the choice in
``<mmar cache>/inference_precision.json`` under the machine, the torch version, the thread count,
MAN's sizes and the fast path's revision: one measurement per machine and model size, not per
process.
"""

from __future__ import annotations

import functools
import hashlib
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from mmar.utils import write_json

CHOICES = ("auto", "fp32", "bf16", "int8")
CACHE_FILE = "inference_precision.json"
BF16_FLAGS = ("avx512_bf16", "amx_bf16")
MEASURED_BATCHES = (1, 64)
REPEATS = 3
# Part of the cache key: raised whenever the fast path's float32 / bf16 balance changes (2: the
# blocks keep their activations in bf16), so that a choice timed on an older engine is timed again.
ENGINE_REVISION = 2


def check(precision: str) -> str:
    if precision not in CHOICES:
        raise ValueError(f"precision must be one of {CHOICES}, got {precision!r}")
    return precision


def cpuinfo(field: str) -> str:
    """The first CPU's ``field`` in Linux ``/proc/cpuinfo`` (empty elsewhere)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""
    line = next((row for row in text.splitlines() if row.split(":")[0].strip() == field), "")
    return line.partition(":")[2].strip()


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (Linux ``/proc/cpuinfo``; empty elsewhere)."""
    return frozenset(cpuinfo("flags").split())


def has_bf16_units(device: torch.device) -> bool:
    """Whether the device multiplies bf16 natively (CUDA from Ampere on; x86 with the flags)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(cpu_flags() & set(BF16_FLAGS))


def machine_key(device: torch.device) -> str:
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
    else:
        flags = hashlib.sha1(" ".join(sorted(cpu_flags())).encode()).hexdigest()[:12]
        name = f"{platform.processor() or platform.machine()} flags {flags}"
    return f"{device.type} {name} | torch {torch.__version__} | threads {torch.get_num_threads()}"


def model_key(man) -> str:
    c = man.config
    sizes = f"man d{c.depth} w{c.width} h{c.heads} v{c.out_dim} scales {list(c.scales)}"
    return f"{sizes} | engine {ENGINE_REVISION}"


def cache_path() -> Path:
    from mmar.paths import cache_dir

    return cache_dir() / CACHE_FILE


def resolve(precision: str, man) -> str:
    """A concrete precision for ``man`` (``auto`` measured once per machine and model size)."""
    if check(precision) != "auto":
        return precision
    device = next(man.parameters()).device
    if not has_bf16_units(device):
        return "fp32"

    def choose() -> dict:
        seconds = {p: measure(man, p) for p in ("fp32", "bf16")}
        faster = all(seconds["bf16"][b] < seconds["fp32"][b] for b in seconds["fp32"])
        return {"choice": "bf16" if faster else "fp32", "seconds": seconds}

    return measured_once(cache_path(), f"{machine_key(device)} | {model_key(man)}", choose)


def measured_once(path: Path, key: str, choose: Callable[[], dict]) -> str:
    """``choose()``'s ``{"choice": ..., "seconds": ...}`` for ``key``, measured the first time
    and kept in the JSON file ``path`` (written atomically: several processes may measure at
    once, and the last complete file wins)."""
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        cached = {}
    if key not in cached:
        cached[key] = choose()
        write_json(path, cached)
    return cached[key]["choice"]


def measure(man, precision: str, batches=MEASURED_BATCHES, repeats: int = REPEATS) -> dict:
    """Median seconds of one window's blocks (every scale) per batch size, random inputs."""
    from mmar.models.fast import FastMAN

    engine, c = FastMAN(man, precision), man.config
    device = next(man.parameters()).device
    result = {}
    with torch.inference_mode():
        for batch in batches:
            shape = (batch, c.scales[-1], c.tracker_joints, c.tracker_dim)
            control = man.sac(torch.randn(shape, device=device))
            steps = [
                (start, end, torch.randn(batch, end - start, c.width, device=device))
                for start, end in man._steps()
            ]
            _window(engine, control, steps)  # warm-up: allocator, kernel choice, weight packing
            times = []
            for _ in range(repeats):
                started = time.perf_counter()
                _window(engine, control, steps)
                times.append(time.perf_counter() - started)
            result[str(batch)] = statistics.median(times)
    return result


def _window(engine, control, steps) -> None:
    run = engine.stepper(control)
    for start, end, content in steps:
        out = run(content, start, end)
    if out.is_cuda:
        torch.cuda.synchronize(out.device)
