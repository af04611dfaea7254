"""glibc keeps freed large blocks for reuse once training has tuned it (mmar.allocator)."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

# Minor page faults of a repeated "step" that allocates large blocks and frees them, as a training
# step's activations: glibc's default mmaps each block afresh every step (each of its pages faults
# again, 4 KiB each, fewer with transparent huge pages); retained, the heap the first few steps grew
# serves the later ones.
PROBE = """
import resource, sys
import torch
from mmar.allocator import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == "retain" else False
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(8):
    before = faults()
    blocks = [torch.ones(n * 2**20) for n in (12, 16, 10)]  # 48, 64 and 40 MiB
    del blocks
print(applied, faults() - before)
"""


def last_step_faults(mode: str) -> tuple[bool, int]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    ).stdout.split()
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's allocator only")
def test_freed_memory_is_reused_without_page_faults():
    applied, retained = last_step_faults("retain")
    assert applied
    _, default = last_step_faults("default")
    assert default > 0  # the default gives the block back and faults it in again
    assert retained * 10 < default
