"""How ``mmar bench`` counts and times: FLOPs from ``torch.utils.flop_counter``, medians of calls.

FLOPs are 2 per multiply-add of matrix products, convolutions and attention; elementwise work
(norms, softmax, activations) is left out. Counting runs with torch's fused inference kernel of
``nn.TransformerEncoderLayer`` disabled, since the counter does not see inside it (the plain path
runs the same products). The CPU attention kernel that ``F.scaled_dot_product_attention`` picks is
unknown to the counter; it is mapped to the attention formula here, and oneDNN's Linear (MAN's fast
path, :mod:`mmar.models.linears`) to the Linear's.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable, Iterator

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from mmar.models.linears import FLOP_FORMULAS


def _cpu_attention(query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


ATTENTION = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_attention}
FORMULAS = {**ATTENTION, **FLOP_FORMULAS}  # and oneDNN's Linear, which the fast path runs


def flops(fn: Callable, *args) -> int:
    """FLOPs of ``fn(*args)`` (see the module doc)."""
    counter = FlopCounterMode(display=False, custom_mapping=FORMULAS)
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with counter:
            fn(*args)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return counter.get_total_flops()


@contextlib.contextmanager
def threads(count: int) -> Iterator[None]:
    """torch's intra-op thread count set to ``count`` within the block, restored after it."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def synchronize(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def call_seconds(
    fn: Callable[[], object], warmup: int, repeats: int, device: torch.device | str = "cpu"
) -> list[float]:
    """Wall seconds of ``repeats`` calls of ``fn()`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        synchronize(device)
        started = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - started)
    return times


def median_seconds(fn: Callable[[], object], warmup: int, repeats: int, device="cpu") -> float:
    return statistics.median(call_seconds(fn, warmup, repeats, device))


def interleaved_seconds(
    fns: dict[str, Callable[[], object]], warmup: int, repeats: int, device="cpu"
) -> dict[str, float]:
    """Median seconds of each ``fn``, their calls taken in turn (round robin), so that a change of
    load on a shared machine falls on all of them alike and their ratios stay comparable."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            times[name] += call_seconds(fn, 0, 1, device)
    return {name: statistics.median(t) for name, t in times.items()}


READ_BYTES = 512 * 2**20  # well past any CPU's last-level cache


def read_bandwidth(device="cpu", count: int | None = None, repeats: int = 7) -> float:
    """Bytes/s this device streams from memory: the median of summing a 512 MiB float32 tensor
    (a read with next to no arithmetic), on ``count`` threads (default: the current count)."""
    data = torch.ones(READ_BYTES // 4, device=device)
    with threads(count or torch.get_num_threads()):
        seconds = median_seconds(data.sum, 2, repeats, device)
    return READ_BYTES / seconds


def stored_bytes(*modules: torch.nn.Module) -> int:
    """Bytes of the tensors the modules hold (parameters, buffers, fbgemm's packed int8 weights):
    what a call that uses each once reads from memory when none of it is in cache."""
    tensors: dict[int, torch.Tensor] = {}  # by id, each kept alive so that no id is reused
    for module in modules:
        for m in module.modules():
            held = [*m.parameters(recurse=False), *m.buffers(recurse=False)]
            packed = getattr(m, "_packed_params", None)
            if packed is not None and hasattr(packed, "_weight_bias"):
                held += [t for t in packed._weight_bias() if t is not None]  # fresh unpacked copies
            tensors |= {id(t): t for t in held}  # an id seen before is the same live tensor
    return sum(t.numel() * t.element_size() for t in tensors.values())
