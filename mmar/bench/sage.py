"""Size and per-window inference cost of SAGE at its published sizes (conf/model/sage.yaml).

One online-protocol call samples the upper latent (DDIM, ``--steps`` denoiser passes), then the
lower latent from it (as many passes), then runs the full-body decoder; time per window is that
call divided by the batch, best of ``--repeats``, on ``--threads`` intra-op threads. The GRU
refiner runs once per output frame over the whole sequence: its cost is given per frame, apart.
Untrained weights cost the same as trained ones. Parameters count all five trained networks (the
part VQ-VAEs only serve training; the paper's 137.35 M counts them too).

FLOPs per window as in ``mmar bench generator`` (``torch.utils.flop_counter``, batch 1, 2 FLOPs
per multiply-add, elementwise work left out); the GRU's fused kernel is not counted. Each batch's
achieved GFLOP/s is set against the reference workload's float32 figure (``efficiency``).
"""

from __future__ import annotations

import argparse

import torch

from mmar.bench import efficiency
from mmar.bench.generator import best_seconds, count, flops
from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.models.sage.decoder import FullBodyDecoder, FullBodyDecoderConfig, SagePredictor
from mmar.models.sage.diffusion import DenoiserConfig, LatentDenoiser
from mmar.models.sage.vqvae import SageTokenizerConfig, SageTokenizers

PAPER = {"params": 137.35e6, "gflops": 4.11, "fps": 13.81}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16], help="windows per call")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many calls")
    parser.add_argument("--steps", type=int, default=5, help="DDIM steps per denoiser")
    parser.add_argument("--frames", type=int, default=1000, help="sequence length for the GRU")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")


def frozen(module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    return module.eval().requires_grad_(False).to(device)


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    upper = frozen(LatentDenoiser(DenoiserConfig()), device)
    lower = frozen(LatentDenoiser(DenoiserConfig(cond_latent_dim=384)), device)
    decoder = frozen(FullBodyDecoder(FullBodyDecoderConfig()), device)
    refiner = frozen(MotionRefiner(RefinerConfig(bidirectional=False)), device)
    with torch.device("meta"):  # counted, never run: no memory, no initialisation
        tokenizers = SageTokenizers(SageTokenizerConfig())
    params = {
        "vqvaes": count(tokenizers), "upper_denoiser": count(upper),
        "lower_denoiser": count(lower), "decoder": count(decoder), "refiner": count(refiner),
    }  # fmt: skip
    params["total"] = sum(params.values())
    params["at_inference"] = params["total"] - params["vqvaes"]
    predictor = SagePredictor(upper, lower, decoder, steps=args.steps, seed=0)

    one = torch.randn(1, 20, 3, 18, device=device)
    timing = {}
    with torch.inference_mode():
        predictor_flops = flops(predictor, one)
        for batch in args.batches:
            seconds = best_seconds(predictor, torch.randn(batch, 20, 3, 18, device=device),
                                   args.repeats)  # fmt: skip
            timing[str(batch)] = {
                "ms_per_window": 1000 * seconds / batch, "windows_per_second": batch / seconds,
                **efficiency(predictor_flops, batch / seconds, "fp32", device),
            }  # fmt: skip
        sequence = torch.randn(1, args.frames, 22, 6, device=device)
        refiner_seconds = best_seconds(refiner, sequence, args.repeats)
    return {
        "params": params, "paper": PAPER, "steps": args.steps, "threads": args.threads,
        "device": str(device), "timing": timing,
        "flops_per_window": {"predictor": predictor_flops},
        "macs_per_window": {"predictor": predictor_flops / 2},
        "refiner_ms_per_frame": 1000 * refiner_seconds / args.frames,
    }  # fmt: skip
