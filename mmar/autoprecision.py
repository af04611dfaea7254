"""``precision: auto`` for training: the faster of float32 and bf16 mixed precision on this
machine, measured once.

On a CPU without bf16 dot products (no ``avx512_bf16`` / ``amx_bf16``:
:func:`mmar.models.precision.has_bf16_units`) it is float32 without measuring: there autocast
to bf16 runs several times slower. Elsewhere (a CUDA GPU, a CPU with bf16 units) one training
step (forward and backward) of a Transformer encoder layer at the released width (512, batch 64
windows of 35 tokens) is timed in both, and bf16 is chosen only when it is at least
:data:`MARGIN` faster. The choice is cached in ``<mmar cache>/training_precision.json`` under
the machine, the torch version and the thread count, so the stage cache keys of every later
job name the same concrete precision.
"""

from __future__ import annotations

import torch

from mmar.bench.measure import median_seconds
from mmar.models.precision import has_bf16_units, machine_key, measured_once

CACHE_FILE = "training_precision.json"
LIGHTNING = {"fp32": "32-true", "bf16": "bf16-mixed"}
MARGIN = 1.1  # bf16 must be this many times faster to be chosen
WARMUP, REPEATS = 1, 5


def resolve(precision: str, accelerator: str = "cpu") -> str:
    """Lightning's precision for a stage: ``precision`` itself, or what ``auto`` chose here."""
    if precision != "auto":
        return precision
    use_gpu = accelerator in ("gpu", "cuda") and torch.cuda.is_available()
    device = torch.device("cuda" if use_gpu else "cpu")
    if not has_bf16_units(device):
        return LIGHTNING["fp32"]
    from mmar.paths import cache_dir

    def choose() -> dict:
        seconds = {p: step_seconds(p, device) for p in LIGHTNING}
        choice = "bf16" if seconds["fp32"] >= MARGIN * seconds["bf16"] else "fp32"
        return {"choice": choice, "seconds": seconds}

    return LIGHTNING[measured_once(cache_dir() / CACHE_FILE, machine_key(device), choose)]


def step_seconds(precision: str, device: torch.device) -> float:
    """Median seconds of a training step of the measured layer in ``precision``."""
    torch.manual_seed(0)
    layer = torch.nn.TransformerEncoderLayer(512, 8, 2048, batch_first=True, norm_first=True)
    layer = layer.to(device)
    x = torch.randn(64, 35, 512, device=device)

    def step() -> None:
        with torch.autocast(device.type, torch.bfloat16, enabled=precision == "bf16"):
            loss = layer(x).float().square().mean()
        loss.backward()

    return median_seconds(step, WARMUP, REPEATS, device)
