"""Keep freed memory in the process for reuse while training on the CPU (glibc only).

glibc's malloc serves every block over its mmap threshold (at most 32 MiB) with a fresh ``mmap``
and hands it back to the kernel when freed, so the next allocation of that size page-faults every
page in again (the kernel zeroes each one). A training step allocates and frees the same large
activations every step: at the released MAN batch (512 windows of 35 tokens, 37-147 MB tensors)
those faults took a third of the step on the 2-core CPU of docs/speed.md (15.4 against 22.8
windows/s; 19.2 M against 2.8 M minor faults over three steps, most of them the first step's). With
``M_MMAP_MAX = 0`` and a trim threshold above any step's working set, freed blocks stay in the heap:
after two or three steps it has grown to what a step needs and every later step reuses it without
a fault (batch 256: 0 faults a step from the third on, against 18-830 thousand). The process keeps
its peak memory until it exits (7.4 against 6.3-6.4 GB at batch 256), the usual price of a training
process.

Inference in batches has the same pattern (a batch-64 window allocates its 73 MB KV cache afresh,
then the products' outputs), so the ``mmar`` commands that run models do this too
(:data:`mmar.cli.RETAINS_MEMORY`); a library caller decides for its own process.

Other C libraries (musl, macOS, Windows) have their own allocators; there this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import platform

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc's mallopt parameters (malloc.h)
NEVER_TRIM = 2**31 - 1  # mallopt takes an int: about 2 GiB of free heap top kept
_applied: bool | None = None


def retain_freed_memory() -> bool:
    """Make glibc keep freed blocks for reuse (see the module doc); once per process.

    Returns whether the allocator now does so (False where the C library is not glibc)."""
    global _applied
    if _applied is None:
        _applied = _mallopt_glibc()
    return _applied


def retaining() -> bool:
    """Whether this process keeps freed memory (:func:`retain_freed_memory` ran and applied)."""
    return bool(_applied)


def _mallopt_glibc() -> bool:
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        applied = bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(
            libc.mallopt(M_TRIM_THRESHOLD, NEVER_TRIM)
        )
    except (OSError, AttributeError) as error:
        log.warning(
            "could not tune glibc's allocator (%s); the process runs with its defaults", error
        )
        return False
    if not applied:
        log.warning("glibc's mallopt refused the settings; the process runs with its defaults")
    return applied
