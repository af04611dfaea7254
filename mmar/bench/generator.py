"""Size and per-window inference cost of the released generator: MAN (with SAC) + the S1 decoder.

The released preset is MAN depth 8, width 512, 8 heads over the S1 tokenizer (codebook 1024 x 64,
scales 5/10/20, 4 decoder layers). Time per window is that of one online-protocol predictor call
(KV-cached generation, then the decoder) divided by the batch, best of ``--repeats``, on
``--threads`` intra-op threads; untrained weights cost the same as trained ones.

FLOPs per window come from ``torch.utils.flop_counter`` at batch 1, which counts matrix products,
convolutions and attention (2 FLOPs per multiply-add) and leaves out elementwise work (norms,
softmax, activations); they are given for MAN alone (generation, soft decoding's probability-codebook
product included) and for MAN + decoder. The paper's 1.47 GFLOPs does not state its scope or
whether it counts multiply-adds; ``macs`` halves the FLOPs for that comparison.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.motionmar import MotionMARPredictor
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig

DECODINGS = {"soft": {"mode": "soft", "tau": 2.75}, "argmax": {"mode": "argmax"}}
PAPER = {"man_with_sac_params": 40.51e6, "tokenizer_params": 26.4e6, "gflops": 1.47}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 256], help="windows per call")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many calls")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--decodings", nargs="+", choices=list(DECODINGS), default=list(DECODINGS))


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def decoder_params(tokenizer: MotionTokenizer) -> int:
    """What inference runs of the tokenizer: codebook, phi convs, tracker input, decoder, head."""
    parts = (tokenizer.quantizer, tokenizer.tracker_proj, tokenizer.decoder, tokenizer.head)
    return sum(count(part) for part in parts if part is not None)


def _cpu_attention(query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


# The counter knows the CUDA attention kernels; the CPU one that F.scaled_dot_product_attention
# picks would otherwise count as 0 FLOPs.
ATTENTION = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_attention}


def flops(fn, *args) -> int:
    """FLOPs of ``fn(*args)`` (``torch.utils.flop_counter``, attention on the CPU included). The
    fused inference kernel of ``nn.TransformerEncoderLayer`` (SAGE's stacks) is invisible to the
    counter, so counting runs that layer's plain path (the same products)."""
    counter = FlopCounterMode(display=False, custom_mapping=ATTENTION)
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with counter:
            fn(*args)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return counter.get_total_flops()


def best_seconds(fn, trackers: torch.Tensor, repeats: int) -> float:
    fn(trackers)  # warm-up: allocator, kernel selection
    times = []
    for _ in range(repeats):
        if trackers.is_cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn(trackers)
        if trackers.is_cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return min(times)


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    tokenizer = MotionTokenizer(TokenizerConfig()).eval().requires_grad_(False).to(device)
    man = MotionAutoregressiveNetwork(MANConfig()).eval().requires_grad_(False).to(device)
    params = {
        "man_with_sac": count(man), "sac": count(man.sac), "tokenizer": count(tokenizer),
        "decoder_at_inference": decoder_params(tokenizer),
    }  # fmt: skip
    params["man_plus_decoder"] = params["man_with_sac"] + params["decoder_at_inference"]

    one = torch.randn(1, 20, 3, 18, device=device)
    results = {"params": params, "paper": PAPER, "threads": args.threads, "device": str(device)}
    for name in args.decodings:
        decoding = DECODINGS[name]
        predictor = MotionMARPredictor(tokenizer, man, decoding)
        man_flops, total_flops = flops(predictor.generate, one), flops(predictor, one)
        timing = {}
        for batch in args.batches:
            trackers = torch.randn(batch, 20, 3, 18, device=device)
            with torch.inference_mode():
                seconds = best_seconds(predictor, trackers, args.repeats)
                decode = partial(tokenizer.decode, predictor.generate(trackers))
                decoder_seconds = best_seconds(decode, trackers, args.repeats)
            timing[str(batch)] = {
                "ms_per_window": 1000 * seconds / batch,
                "decoder_ms_per_window": 1000 * decoder_seconds / batch,
                "windows_per_second": batch / seconds,
            }
        results[name] = {
            "decoding": decoding, "timing": timing,
            "flops_per_window": {"man": man_flops, "man_plus_decoder": total_flops},
            "macs_per_window": {"man": man_flops / 2, "man_plus_decoder": total_flops / 2},
        }  # fmt: skip
    return results
