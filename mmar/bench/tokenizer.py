"""Tokenizer training throughput (windows/s) and the parameter count of the published S1 preset.

A step is what training does per batch: the forward pass, every loss term at the release's weights
(FK included), the backward pass and an AdamW step, on random windows of the right shapes (speed does
not depend on the values). A few warm-up steps come first; the figure is the median of the timed
steps, with the achieved GFLOP/s of forward + backward (``torch.utils.flop_counter`` over one step)
against the reference workload's float32 figure. ``tiny`` is the test-sized preset, ``s1`` the
published one (docs/model.md); ``mmar bench training`` measures every stage at the released sizes.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from mmar.bench import efficiency, peak_rss_mb
from mmar.bench.measure import flops

PRESETS = {
    "tiny": {
        "width": 64, "heads": 2, "enc_layers": 1, "dec_layers": 1, "code_dim": 16,
        "codebook_size": 64,
    },
    "s1": {},  # TokenizerConfig's defaults are the S1 preset
}  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--presets", nargs="+", choices=list(PRESETS), default=list(PRESETS))
    parser.add_argument("--batch", type=int, default=512, help="windows per step")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5, help="timed steps")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")


def parameter_count(model: dict) -> int:
    from mmar.models import MotionTokenizer, TokenizerConfig

    return sum(p.numel() for p in MotionTokenizer(TokenizerConfig(**model)).parameters())


def _random_batch(size: int, device: str) -> dict[str, torch.Tensor]:
    shapes = {"targets": (22, 6), "trackers": (3, 18), "positions": (22, 3)}
    return {k: torch.randn(size, 20, *s, device=device) for k, s in shapes.items()}


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def throughput(model: dict, batch: int, warmup: int, steps: int, device: str) -> dict:
    from mmar.body import Skeleton
    from mmar.stages.tokenizer import TokenizerStage

    data = {
        "tracked_joints": [15, 20, 21], "rest_joints": Skeleton.smplh_male().rest_joints.tolist(),
        "fps": 60, "window": 20,
    }  # fmt: skip
    stage = TokenizerStage({"model": model}, data).to(device).train()
    optimizer = stage.configure_optimizers()["optimizer"]
    windows = _random_batch(batch, device)

    def train_step() -> None:
        terms, _ = stage.loss_terms(windows)
        loss = stage.weighted(terms)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step_flops = flops(train_step)  # one more step, before the warm-up ones
    seconds = []
    for i in range(warmup + steps):
        _sync(device)
        start = time.perf_counter()
        train_step()
        _sync(device)
        if i >= warmup:
            seconds.append(time.perf_counter() - start)
    step = statistics.median(seconds)
    return {
        "batch": batch, "step_seconds": step, "windows_per_second": batch / step,
        "parameters": sum(p.numel() for p in stage.model.parameters()),
        "flops_per_window": step_flops / batch,
        **efficiency(step_flops / batch, batch / step, "fp32", device),
    }  # fmt: skip


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    presets = {
        name: throughput(PRESETS[name], args.batch, args.warmup, args.steps, args.device)
        for name in args.presets
    }
    return {
        "s1_parameters": parameter_count(PRESETS["s1"]), "device": args.device,
        "threads": args.threads, "warmup": args.warmup, "steps": args.steps, "presets": presets,
        **peak_rss_mb(),
    }  # fmt: skip
