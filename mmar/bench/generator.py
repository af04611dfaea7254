"""Size and inference cost of the released generator: MAN (with SAC) + the S1 decoder (+ the MRN).

The released preset is MAN depth 8, width 512, 8 heads over the S1 tokenizer (codebook 1024 x 64,
scales 5/10/20, 4 decoder layers) and the bidirectional MRN; untrained weights cost the same as
trained ones. Two parts:

- ``soft`` / ``argmax`` (what ``mmar tables`` reads): the exact path, time per window of one
  online-protocol predictor call (KV-cached generation, then the decoder) divided by the batch,
  best of ``--repeats``, on ``--threads`` intra-op threads, with the achieved GFLOP/s and the
  efficiency against the reference workload (``mmar bench reference``);
- ``online`` (:mod:`mmar.bench.online`): output frames/s of the online protocol per path (exact,
  fast fp32 / bf16 / int8) and batch, end to end at batch 1 with the MRN, the latency of
  ``stream().step``, and ``targets``: issue 18's bounds per path, met or not. ``bounds`` holds
  those the issue sets, on the path a user gets: the fast path in the precision ``auto`` picks on
  this machine (``chosen_precision``), end to end on ``--threads`` threads. A missed bound makes
  the command exit 1; the other paths' checks are there to compare (the exact path is the
  published-protocol one, and fp32 or int8 are a user's explicit choice).

FLOPs per window come from ``torch.utils.flop_counter`` at batch 1, which counts matrix products,
convolutions and attention (2 FLOPs per multiply-add) and leaves out elementwise work (norms,
softmax, activations); they are given for MAN alone (generation, soft decoding's
probability-codebook product included) and for MAN + decoder. The paper's 1.47 GFLOPs does not state its scope or
whether it counts multiply-adds; ``macs`` halves the FLOPs for that comparison.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import torch

from mmar.bench import efficiency
from mmar.bench.measure import ATTENTION, flops  # noqa: F401 (mmar bench sage, tests)
from mmar.bench.online import PATHS
from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.motionmar import MotionMARPredictor
from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig
from mmar.reconstructor import CONTEXT, LOOKAHEAD

DECODINGS = {"soft": {"mode": "soft", "tau": 2.75}, "argmax": {"mode": "argmax"}}
PAPER = {"man_with_sac_params": 40.51e6, "tokenizer_params": 26.4e6, "gflops": 1.47, "fps": 61.76}
# Issue 18's bounds: batch-64 efficiency, batch-1 end to end against the reference's fp32
# windows/s, stream p99 over median, and on a GPU 10x the paper's FPS at batch 1.
TARGETS = {"efficiency_batch64": 1.0, "end_to_end_batch1_vs_reference": 0.4,
           "stream_p99_over_median": 1.5, "cuda_fps_batch1": 10 * PAPER["fps"]}  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--batches", type=int, nargs="+", default=[1, 64, 256], help="windows per call"
    )
    parser.add_argument("--repeats", type=int, default=3, help="best of this many calls")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--decodings", nargs="+", choices=list(DECODINGS), default=list(DECODINGS))
    parser.add_argument(
        "--paths", nargs="+", choices=list(PATHS), default=list(PATHS),
        help="inference paths of the online section (exact, fast fp32 / bf16 / int8)",
    )  # fmt: skip
    parser.add_argument("--stream-seconds", type=float, default=8.0, help="streamed take (0: skip)")
    parser.add_argument(
        "--stream-threads", type=int, nargs="+", default=[1, 2],
        help="threads while streaming, and for batch 1 end to end",
    )  # fmt: skip


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def decoder_params(tokenizer: MotionTokenizer) -> int:
    """What inference runs of the tokenizer: codebook, phi convs, tracker input, decoder, head."""
    parts = (tokenizer.quantizer, tokenizer.tracker_proj, tokenizer.decoder, tokenizer.head)
    return sum(count(part) for part in parts if part is not None)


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


def released(device: torch.device):
    """The S1 tokenizer, MAN with SAC and bidirectional MRN, frozen, with seeded random weights."""
    torch.manual_seed(0)
    networks = (MotionTokenizer(TokenizerConfig()), MotionAutoregressiveNetwork(MANConfig()),
                MotionRefiner(RefinerConfig()))  # fmt: skip
    return [net.eval().requires_grad_(False).to(device) for net in networks]


def exact_path(tokenizer, man, name: str, batches, repeats: int, device) -> dict:
    """One decoding's exact-path figures, as ``mmar tables`` reads them."""
    one = torch.randn(1, 20, 3, 18, device=device)
    decoding = DECODINGS[name]
    predictor = MotionMARPredictor(tokenizer, man, decoding)
    man_flops, total_flops = flops(predictor.generate, one), flops(predictor, one)
    timing = {}
    for batch in batches:
        trackers = torch.randn(batch, 20, 3, 18, device=device)
        with torch.inference_mode():
            seconds = best_seconds(predictor, trackers, repeats)
            decode = partial(tokenizer.decode, predictor.generate(trackers))
            decoder_seconds = best_seconds(decode, trackers, repeats)
        timing[str(batch)] = {
            "ms_per_window": 1000 * seconds / batch,
            "decoder_ms_per_window": 1000 * decoder_seconds / batch,
            "windows_per_second": batch / seconds,
            **efficiency(total_flops, batch / seconds, "fp32", device),
        }
    return {
        "decoding": decoding, "timing": timing,
        "flops_per_window": {"man": man_flops, "man_plus_decoder": total_flops},
        "macs_per_window": {"man": man_flops / 2, "man_plus_decoder": total_flops / 2},
    }  # fmt: skip


def online_section(tokenizer, man, refiner, args, device) -> dict:
    from mmar.bench import online

    paths = [p for p in args.paths if not (p == "int8" and device.type != "cpu")]
    models = online.predictors(tokenizer, man, DECODINGS["soft"], paths)
    with torch.inference_mode():
        one = torch.randn(1, 20, 3, 18, device=device)
        window_flops = online.path_flops(tokenizer, man, DECODINGS["soft"], paths, one)
        result = {
            "decoding": DECODINGS["soft"], "flops_per_window": window_flops,
            "throughput": online.throughput(models, window_flops, args.batches, args.repeats,
                                            device),
            "end_to_end_batch1": {
                f"threads{n}": online.end_to_end(models, refiner, window_flops,
                                                 CONTEXT + 1 + LOOKAHEAD, CONTEXT, args.repeats,
                                                 device, n)
                for n in args.stream_threads
            },
        }  # fmt: skip
        if "1" in result["throughput"]:
            result["bandwidth_batch1"] = online.bandwidth(models, result["throughput"]["1"], device)
    if args.stream_seconds > 0:
        result["stream"] = {
            f"threads{n}": online.stream_latency(models, refiner, args.stream_seconds, n)
            for n in args.stream_threads
        }
    return result


def targets(online: dict, device: torch.device) -> dict:
    """Each of issue 18's bounds per path: the measured value and whether it is met."""
    checks = {}
    batch64 = online["throughput"].get("64", {})
    for path, figures in batch64.items():
        value = figures.get("efficiency_interleaved", figures["efficiency"])
        checks[f"efficiency_batch64/{path}"] = (value, value >= TARGETS["efficiency_batch64"])
    for threads, paths in online["end_to_end_batch1"].items():
        for path, figures in paths.items():
            if isinstance(figures, dict):
                value = figures["vs_reference_fp32_interleaved"]
                checks[f"end_to_end_batch1/{threads}/{path}"] = (
                    value, value >= TARGETS["end_to_end_batch1_vs_reference"]
                )  # fmt: skip
    for threads, streams in online.get("stream", {}).items():
        for path, figures in streams.items():
            if isinstance(figures, dict):
                value = figures["p99_over_median"]
                checks[f"stream_p99_over_median/{threads}/{path}"] = (
                    value, value <= TARGETS["stream_p99_over_median"]
                )  # fmt: skip
    if device.type == "cuda" and "1" in online["throughput"]:
        best = max(f["frames_per_second"] for f in online["throughput"]["1"].values())
        checks["cuda_fps_batch1"] = (best, best >= TARGETS["cuda_fps_batch1"])
    return {name: {"value": value, "met": met} for name, (value, met) in checks.items()}


def bounds(checks: dict, chosen: str, threads: int) -> dict:
    """The checks of :func:`targets` that issue 18 sets: batch-64 efficiency, batch-1 end to end
    on ``threads`` threads and the stream's latency on every thread count measured, all on the
    fast path in the precision ``chosen``; and the GPU's batch-1 frames/s where there is one. A
    bound the run did not measure (``--paths``, ``--batches`` or ``--stream-seconds 0`` left it
    out) is not met: the run cannot say it holds."""
    required = (f"efficiency_batch64/{chosen}", f"end_to_end_batch1/threads{threads}/{chosen}")
    stream = f"stream_p99_over_median/{chosen}"

    def wanted(name: str) -> bool:
        if name.startswith("stream_p99_over_median/"):
            return name.endswith(f"/{chosen}")
        return name in (*required, "cuda_fps_batch1")

    chosen_checks = {name: check for name, check in checks.items() if wanted(name)}
    missing = [name for name in required if name not in chosen_checks]
    if not any(name.startswith("stream_p99_over_median/") for name in chosen_checks):
        missing.append(stream)
    note = f"not measured: the run left out the {chosen} path here"
    return chosen_checks | {name: {"value": None, "met": False, "note": note} for name in missing}


def run(args: argparse.Namespace) -> dict:
    from mmar.models.precision import resolve

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    tokenizer, man, refiner = released(device)
    params = {
        "man_with_sac": count(man), "sac": count(man.sac), "tokenizer": count(tokenizer),
        "decoder_at_inference": decoder_params(tokenizer), "refiner": count(refiner),
    }  # fmt: skip
    params["man_plus_decoder"] = params["man_with_sac"] + params["decoder_at_inference"]
    results = {"params": params, "paper": PAPER, "threads": args.threads, "device": str(device)}
    for name in args.decodings:
        results[name] = exact_path(tokenizer, man, name, args.batches, args.repeats, device)
    results["online"] = online_section(tokenizer, man, refiner, args, device)
    results["targets"] = targets(results["online"], device)
    if device.type != "cuda":
        note = "not measured: no GPU in this run"
        results["targets"]["cuda_fps_batch1"] = {"value": None, "met": None, "note": note}
    results["chosen_precision"] = chosen = resolve("auto", man)
    results["bounds"] = bounds(results["targets"], chosen, args.threads)
    results["ok"] = all(t["met"] is not False for t in results["bounds"].values())
    return results
