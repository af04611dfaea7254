"""A fixed reference workload: what this machine achieves on a plain Transformer, in GFLOP/s.

An 8-layer pre-norm ``nn.TransformerEncoder`` (width 512, 8 heads, FFN 2048, ReLU, batch-first)
over 35 tokens at batch 64, in inference mode on 2 threads: the median of 7 calls after 3 warm-ups,
in float32 (torch's fused inference kernel) and under bf16 autocast. That is MAN's shape (35
tokens, width 512, depth 8) as torch's own tuned layer runs it, so MAN's achieved GFLOP/s divided
by the reference's in the same precision (the *efficiency*) says how close mmar gets to what the
machine gives a standard model. FLOPs (``mmar.bench.measure.flops``, attention included) are 1.78
GFLOPs per window: 1.76 of linears, 0.02 of attention.

Every ``mmar bench`` record carries this, measured in the same run (``mmar.bench.cli``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from functools import partial

import torch
from torch import nn

from mmar.bench.measure import flops, median_seconds, threads

WIDTH, HEADS, FFN, DEPTH, TOKENS = 512, 8, 2048, 8, 35
BATCH, THREADS, WARMUP, REPEATS = 64, 2, 3, 7
PRECISIONS = ("fp32", "bf16")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cpu", help="cpu or cuda")


def encoder(device: torch.device | str = "cpu") -> nn.TransformerEncoder:
    torch.manual_seed(0)
    layer = nn.TransformerEncoderLayer(
        WIDTH, HEADS, FFN, batch_first=True, norm_first=True, device=device
    )
    model = nn.TransformerEncoder(layer, DEPTH, enable_nested_tensor=False)
    return model.eval().requires_grad_(False)


def autocast(precision: str, device: torch.device):
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def calls(device: torch.device | str = "cpu") -> dict[str, Callable[[], None]]:
    """``reference_<precision>``: one call of the workload each (its threads, inference mode), to
    time in turn with a benchmark's own calls (``mmar.bench.measure.interleaved_seconds``): on a
    shared machine the load then falls on both alike, and their ratio is the steadier figure."""
    device = torch.device(device)
    model, tokens = encoder(device), torch.randn(BATCH, TOKENS, WIDTH, device=device)

    def call(precision: str) -> None:
        with threads(THREADS), torch.inference_mode(), autocast(precision, device):
            model(tokens)

    return {f"reference_{precision}": partial(call, precision) for precision in PRECISIONS}


def measure(device: torch.device | str = "cpu") -> dict:
    """The reference figures, on ``THREADS`` threads (the caller's thread count is restored)."""
    device = torch.device(device)
    with threads(THREADS), torch.inference_mode():
        window_flops = flops(encoder(device), torch.randn(1, TOKENS, WIDTH, device=device))
    figures = {}
    for name, call in calls(device).items():
        seconds = median_seconds(call, WARMUP, REPEATS, device)
        figures[name.removeprefix("reference_")] = {
            "seconds": seconds,
            "windows_per_second": BATCH / seconds,
            "gflops_per_second": BATCH * window_flops / seconds / 1e9,
        }
    workload = dict(
        width=WIDTH, heads=HEADS, ffn=FFN, depth=DEPTH, tokens=TOKENS, batch=BATCH,
        threads=THREADS, warmup=WARMUP, repeats=REPEATS, statistic="median",
    )  # fmt: skip
    return {
        "workload": "8-layer pre-norm nn.TransformerEncoder, inference mode",
        **workload, "device": str(device), "flops_per_window": window_flops, **figures,
    }  # fmt: skip


def run(args: argparse.Namespace) -> dict:
    from mmar.bench import reference_figures

    return reference_figures(args.device)
