"""The online protocol's speed per inference path (``mmar bench generator``'s ``online`` section).

The online protocol generates one 20-frame window per output frame, so output frames/s are windows
per second. Per path (``exact``, the fast path in ``fp32`` / ``bf16`` / ``int8``, docs/speed.md)
and batch: the predictor (SAC + MAN + decoder) timed with the paths' calls in turn (round robin:
load on a shared machine falls on all of them alike), at the reference's batch with the reference
workload in the same rotation. At batch 1 also end to end as a live stream runs it, on 1 and on 2
threads (on shared cores one thread is often the faster: no thread waits for the other at each
of the ~150 small products of a window): the predictor, then the released bidirectional MRN's
output frame of the stream's ``context + 1 + lookahead`` frames (``MotionRefiner.frame``, as the
stream refines), the reference (2 threads) in the rotation; batch 1 against the memory's read
bandwidth (:func:`bandwidth`: a window reads every MAN weight once per scale); and the
latency of ``Reconstructor.stream().step`` (features, predictor, MRN, FK) over a synthetic take,
the paths' streams fed frame by frame in turn.

FLOPs per window are counted on the exact and on the fast path (the fast path does less: AdaLN once
per window); the bf16 and int8 paths run the fast path's products. The GRU's fused kernel is
invisible to the counter: its products are added from its sizes.
"""

from __future__ import annotations

from functools import partial

import numpy as np
import torch
from torch import nn

from mmar.bench import efficiency, interleaved, reference_figures
from mmar.bench.measure import flops, interleaved_seconds, read_bandwidth, stored_bytes, threads
from mmar.bench.reference import BATCH as REFERENCE_BATCH
from mmar.models.motionmar import MotionMARPredictor

PATHS = ("exact", "fp32", "bf16", "int8")


def gru_flops(gru: nn.GRU, frames: int, at: int | None = None) -> int:
    """2 FLOPs per multiply-add of the three gates' input and hidden products, per frame; with
    ``at``, those of ``MotionRefiner.frame`` at that frame (the last layer's directions stop there:
    ``at + 1`` and ``frames - at`` steps)."""
    directions = 2 if gru.bidirectional else 1
    total, inputs = 0, gru.input_size
    for layer in range(gru.num_layers):
        steps = directions * frames
        if at is not None and layer == gru.num_layers - 1:
            steps = at + 1 + (frames - at if gru.bidirectional else 0)
        total += steps * 2 * 3 * gru.hidden_size * (inputs + gru.hidden_size)
        inputs = directions * gru.hidden_size
    return total


def precision_of(path: str) -> str:
    """The precision a path runs in (the exact path is float32)."""
    return "fp32" if path == "exact" else path


def predictors(tokenizer, man, decoding: dict, paths) -> dict[str, MotionMARPredictor]:
    return {
        path: MotionMARPredictor(
            tokenizer, man, decoding, exact=path == "exact", precision=precision_of(path)
        )
        for path in paths
    }


def path_flops(tokenizer, man, decoding: dict, paths, one: torch.Tensor) -> dict[str, int]:
    """FLOPs per window of each path (the bf16 and int8 paths run the fast path's products)."""
    exact = flops(MotionMARPredictor(tokenizer, man, decoding), one)
    fast = flops(MotionMARPredictor(tokenizer, man, decoding, exact=False), one)
    return {path: exact if path == "exact" else fast for path in paths}


def throughput(models, window_flops, batches, repeats: int, device) -> dict:
    """Output frames/s and efficiency per path and batch (see the module doc)."""
    from mmar.bench.reference import calls as reference_calls

    reference, result = reference_calls(device), {}
    for batch in batches:
        trackers = torch.randn(batch, 20, 3, 18, device=device)
        calls = {path: partial(model, trackers) for path, model in models.items()}
        if batch == REFERENCE_BATCH:
            calls |= reference
        seconds = interleaved_seconds(calls, 1, repeats if batch > 1 else 4 * repeats, device)
        result[str(batch)] = {
            path: _figures(batch, seconds, window_flops[path], path, device) for path in models
        }
    return result


def weight_bytes_per_window(predictor: MotionMARPredictor) -> int:
    """The weight bytes one window reads at the least: MAN's blocks and head once per generated
    scale (each scale runs them all; the exact path recomputes the blocks' modulation too), the
    fast path's stacked modulation and SAC once, and the decoder's parts once."""
    from mmar.models.fast import DECODER_PARTS

    man, fast = predictor.man, predictor.fast
    if fast is None:
        per_scale, once, decoder = (
            (man.blocks, man.head_norm, man.head),
            (man.sac,),
            predictor.tokenizer,
        )
    else:
        engine = fast.engine(man)
        per_scale, once = (engine.layers, engine.head), (engine.ada, engine.sac)
        decoder = fast.decoder(predictor.tokenizer)
    parts = [getattr(decoder, p) for p in DECODER_PARTS if getattr(decoder, p) is not None]
    return len(man._steps()) * stored_bytes(*per_scale) + stored_bytes(*once, *parts)


def bandwidth(models, batch1: dict, device) -> dict:
    """Batch 1 against the memory's limit: a window reads every weight of MAN once per scale, too
    many bytes for any cache, so bytes/s, not FLOP/s, bound it. Per path: the weight bytes per
    window, the rate its measured frames/s read them at, and that rate's fraction of the read
    bandwidth measured here (:func:`mmar.bench.measure.read_bandwidth`, same threads)."""
    read = read_bandwidth(device)
    result = {"read_gb_per_second": read / 1e9}
    for path, predictor in models.items():
        weights = weight_bytes_per_window(predictor)
        rate = weights * batch1[path]["frames_per_second"]
        result[path] = {
            "weight_bytes_per_window": weights, "weight_gb_per_second": rate / 1e9,
            "bandwidth_fraction": rate / read,
            "frames_per_second_at_bandwidth": read / weights,
        }  # fmt: skip
    return result


def _figures(batch, seconds: dict, window_flops, path, device) -> dict:
    spent = seconds[path]
    figures = {
        "frames_per_second": batch / spent, "ms_per_frame": 1e3 * spent / batch,
        **efficiency(window_flops, batch / spent, precision_of(path), device),
    }  # fmt: skip
    return interleaved(figures, seconds, device)


def end_to_end(
    models, refiner, window_flops, frames: int, at: int, repeats: int, device, count: int
) -> dict:
    """Batch 1 on ``count`` threads: the predictor, then the MRN's output frame ``at`` of the
    stream's ``frames`` (``MotionRefiner.frame``, as the stream's step refines), with the
    reference's float32 call (on its own 2 threads) in the same rotation."""
    from mmar.bench.reference import calls as reference_calls

    one = torch.randn(1, 20, 3, 18, device=device)
    sequence = torch.randn(1, frames, 22, 6, device=device)
    mrn_flops = flops(refiner.frame, sequence, at) + gru_flops(refiner.gru, frames, at)

    def step(model) -> None:
        with threads(count):
            model(one)
            refiner.frame(sequence, at)

    calls = {path: partial(step, model) for path, model in models.items()}
    calls["reference_fp32"] = reference_calls(device)["reference_fp32"]
    seconds = interleaved_seconds(calls, 2, 4 * repeats, device)
    reference = reference_figures(str(device))["fp32"]["windows_per_second"]
    same_rotation = REFERENCE_BATCH / seconds.pop("reference_fp32")
    result = {"threads": count, "refiner_frames": frames, "refined_frame": at,
              "refiner_flops": mrn_flops,
              "reference_fp32_windows_per_second_interleaved": same_rotation}  # fmt: skip
    for path, spent in seconds.items():
        result[path] = {
            "frames_per_second": 1 / spent,
            "ms_per_frame": 1e3 * spent,
            "vs_reference_fp32_windows_per_second": 1 / spent / reference,
            "vs_reference_fp32_interleaved": 1 / spent / same_rotation,
            **efficiency(window_flops[path] + mrn_flops, 1 / spent, precision_of(path), device),
        }
    return result


def stream_latency(models, refiner, seconds: float, count: int) -> dict:
    """``stream().step`` per path at S1 sizes: median, p99 and max milliseconds after priming."""
    import time

    from mmar.bench.stream import _take
    from mmar.reconstructor import Reconstructor

    with threads(count):
        builds = {path: Reconstructor(m, refiner, (15, 20, 21)) for path, m in models.items()}
        poses = _take(seconds, next(iter(builds.values())))
        streams = {path: r.stream() for path, r in builds.items()}
        ms = {path: [] for path in streams}
        for t in range(len(poses)):
            for path, stream in streams.items():
                started = time.perf_counter()
                stream.step(poses.rotation[t], poses.position[t], poses.observed[t])
                ms[path].append((time.perf_counter() - started) * 1e3)
    window = next(iter(builds.values())).window
    result = {}
    for path, times in ms.items():
        steady = np.asarray(times[window:])
        median, p99 = float(np.median(steady)), float(np.percentile(steady, 99))
        result[path] = {
            "step_ms_median": median, "step_ms_p99": p99, "step_ms_max": float(steady.max()),
            "p99_over_median": p99 / median,
        }  # fmt: skip
    return result | {"frames": len(poses), "threads": count}
