"""Live streaming of a trained model: per-frame latency of ``stream().step`` and, for the released
bidirectional MRN, how far each lookahead's stream is from the whole-recording reconstruction.

The input is a synthetic take of every motion kind (deterministic, no data needed). ``--clips``
also times ``mmar reconstruct`` end to end on a folder of recordings or bodies (e.g. the shared
CMU clips), the model loaded once. ``--precision`` picks MAN's inference path (docs/speed.md). Each
setting's FLOPs per step (``torch.utils.flop_counter`` over one steady step, the GRU's products
added from its sizes) give the achieved GFLOP/s at the median step and the efficiency against the
reference workload.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model", required=True, help="a run record, a stage folder or official:s1"
    )
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the streamed take")
    parser.add_argument(
        "--lookaheads", type=int, nargs="+", default=[0, 5, 10, 20, 40],
        help="bidirectional MRN lookaheads (frames) to compare with the whole recording",
    )  # fmt: skip
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2],
        help="torch intra-op threads (one step is small: a second thread mostly waits for the first)",
    )  # fmt: skip
    parser.add_argument("--clips", type=Path, help="also time mmar reconstruct on this folder")
    parser.add_argument(
        "--precision", choices=["exact", "auto", "fp32", "bf16", "int8"], default="exact",
        help="MAN's inference path: exact, or the fast path in this precision",
    )  # fmt: skip


def _take(seconds: float, model):
    from mmar.data.recording import recording_from_body, tracker_names
    from mmar.data.synthetic import synthesize_take
    from mmar.data.synthetic_motions import KINDS, Segment, Style

    rng = np.random.default_rng(0)
    step = seconds / len(KINDS)
    plan = tuple(Segment(k, i * step, (i + 1) * step) for i, k in enumerate(KINDS))
    poses, trans = synthesize_take(rng, Style.sample(rng), plan, 60.0)
    names = tracker_names(model.tracked_joints)
    body = poses[:, :66].reshape(-1, 22, 3)
    return model.poses(recording_from_body(body, trans, 60.0, model.skeleton, names))


def _stream(model, poses, lookahead: int) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Each output frame's positions, and every step's wall time (ms)."""
    stream, out, ms = model.stream(lookahead=lookahead), {}, []
    for t in range(len(poses)):
        started = time.perf_counter()
        pose = stream.step(poses.rotation[t], poses.position[t], poses.observed[t])
        ms.append((time.perf_counter() - started) * 1e3)
        if pose is not None:
            out[pose.frame] = pose.positions
    out |= {pose.frame: pose.positions for pose in stream.flush()}
    return out, np.asarray(ms)


def _step_flops(model, poses, lookahead: int) -> int:
    """FLOPs of one steady step: after the window and the lookahead have filled."""
    from mmar.bench.measure import flops
    from mmar.bench.online import gru_flops

    stream = model.stream(lookahead=lookahead)
    steady = min(len(poses) - 1, model.window + stream.lookahead + 1)
    for t in range(steady):
        stream.step(poses.rotation[t], poses.position[t], poses.observed[t])
    t = steady
    counted = flops(stream.step, poses.rotation[t], poses.position[t], poses.observed[t])
    if model.refiner is None:
        return counted
    if model.causal:
        return counted + gru_flops(model.refiner.gru, 1)
    return counted + gru_flops(model.refiner.gru, len(stream._pending), stream.context)


def _difference_mm(streamed: dict[int, np.ndarray], whole) -> dict[str, float]:
    errors = np.stack(
        [np.linalg.norm(p - whole.positions[t], axis=-1) for t, p in streamed.items()]
    )
    return {"mean_mm": float(errors.mean() * 1e3), "max_mm": float(errors.max() * 1e3)}


def run(args: argparse.Namespace) -> dict:
    import torch

    import mmar
    from mmar.bench import efficiency

    model = mmar.load(args.model).set_precision(args.precision)
    poses = _take(args.seconds, model)
    started = time.perf_counter()
    whole = model.reconstruct(poses)
    result = {
        "model": Path(args.model).name, "frames": len(poses), "causal": model.causal,
        "reconstruct_s": time.perf_counter() - started, "precision": args.precision,
    }  # fmt: skip
    lookaheads = [0] if model.causal else args.lookaheads
    result["stream"] = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        for lookahead in lookaheads:
            streamed, ms = _stream(model, poses, lookahead)
            steady = ms[model.window :]  # after the padded start
            median, step_flops = float(np.median(steady)), _step_flops(model, poses, lookahead)
            fast = getattr(model.predictor, "fast", None)
            resolved = None if fast is None else fast.resolved
            precision = "bf16" if resolved == "bf16" else "fp32"  # int8 is set against fp32
            result["stream"][f"threads{threads}-lookahead{lookahead}"] = {
                "latency_frames": 0 if model.causal else lookahead,
                "step_ms_median": median, "step_ms_p99": float(np.percentile(steady, 99)),
                "step_ms_max": float(steady.max()), **_difference_mm(streamed, whole),
                "flops_per_step": step_flops,
                **efficiency(step_flops, 1e3 / median, precision),
            }  # fmt: skip
    if args.clips:
        from mmar.reconstruct import _jobs, reconstruct_file

        with tempfile.TemporaryDirectory() as out:
            jobs = _jobs([args.clips], Path(out))
            started = time.perf_counter()
            for path, stem in jobs:
                reconstruct_file(model, path, stem, bvh=False, picture=None)
            result["reconstruct_clips"] = {
                "files": len(jobs), "seconds": time.perf_counter() - started,
            }  # fmt: skip
    return result
