"""Training-step throughput of every MotionMAR stage at the released S1 sizes, with its efficiency.

A step is what training does per batch: the stage's forward pass and every loss term at the
release's weights (FK included; MAN's target tokens looked up, encoded once before the timing as
training encodes them when it starts), the backward pass and the optimiser's step (the release's
AdamW groups, fused under bf16 as training builds it; no gradient clipping or schedule, which are
elementwise), on random inputs of the right shapes (speed does not depend on the values). Per stage,
batch (``--batches``, default 64 and the released batch: 512 windows for the tokenizer and MAN, 1
clip of 500 frames for the MRN) and precision (float32, and bf16 autocast: the release trains MAN in
mixed precision): the median of ``--steps`` timed steps after ``--warmup``, windows/s (the MRN:
clips/s and frames/s), and the achieved GFLOP/s of forward + backward against the reference workload
in the same precision: the reference measured once at the start (``efficiency``) and timed in turn
with the steps (``efficiency_interleaved``, what the bounds are checked on: on a shared machine the
load falls on both alike).

The process keeps freed memory for reuse as training does (:mod:`mmar.allocator`); with
``--compile`` every network is compiled as ``fit.compile`` does (its warm-up steps compile).
FLOPs are counted on one step by ``torch.utils.flop_counter`` (backward included); the GRU's fused
kernel is invisible to it, so its products are added from its sizes, backward as twice forward.
"""

from __future__ import annotations

import argparse

import torch

from mmar.autoprecision import LIGHTNING
from mmar.bench import efficiency, interleaved, peak_rss_mb, reference_figures
from mmar.bench.measure import flops, interleaved_seconds
from mmar.stages.config import optimizer as build_optimizer

STAGES = ("tokenizer", "generator", "refiner")
RELEASED_BATCH = {"tokenizer": 512, "generator": 512, "refiner": 1}
# Issue 18's bounds: efficiency in the chosen (faster) precision, and, where bf16 is the faster,
# windows/s at least twice the release's, as ratios to the reference's float32 windows/s (the
# release's VQ-VAE and VAR steps on the AMX Xeon the issue measured: 0.39x and 0.21x).
TARGETS = {"efficiency": 0.9, "release_vs_reference_fp32": {"tokenizer": 0.39, "generator": 0.21},
           "bf16_over_release": 2.0}  # fmt: skip
CLIP_FRAMES = 500  # the MRN's training clip (mmar.stages.refiner.RefinerSection)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    parser.add_argument(
        "--batches", nargs="+", default=["64", "released"], help="per step: numbers or 'released'"
    )
    parser.add_argument(
        "--precisions", nargs="+", choices=["fp32", "bf16"], default=["fp32", "bf16"]
    )
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--steps", type=int, default=3, help="timed steps (median)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument(
        "--compile", action="store_true",
        help="each stage's network compiled as fit.compile does (the warm-up steps compile)",
    )  # fmt: skip


def dataset() -> dict:
    from mmar.body import Skeleton

    rest = Skeleton.smplh_male().rest_joints.tolist()
    return {"tracked_joints": [15, 20, 21], "rest_joints": rest, "fps": 60, "window": 20}


def random_batch(batch: int, frames: int, device) -> dict[str, torch.Tensor]:
    shapes = {"targets": (22, 6), "trackers": (3, 18), "positions": (22, 3), "pred6d": (22, 6)}
    return {k: torch.randn(batch, frames, *s, device=device) for k, s in shapes.items()}


def build(stage: str, device):
    """The stage at its released defaults and a step ``loss(batch)``; upstream stages random."""
    from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
    from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig
    from mmar.stages.generator import GeneratorStage
    from mmar.stages.refiner import RefinerStage
    from mmar.stages.tokenizer import TokenizerStage

    torch.manual_seed(0)
    if stage == "tokenizer":
        module = TokenizerStage({"model": {}}, dataset())

        def loss(batch):
            return module.weighted(module.loss_terms(batch)[0])

    elif stage == "generator":
        module = GeneratorStage(None, dataset(), MotionTokenizer(TokenizerConfig()))

        def loss(batch):
            return module.loss_terms(batch)[0]

    else:
        tokenizer, man = (
            MotionTokenizer(TokenizerConfig()),
            MotionAutoregressiveNetwork(MANConfig()),
        )
        module = RefinerStage(None, dataset(), tokenizer, man)

        def loss(batch):
            terms = module.loss_terms(module.model(batch["pred6d"]), batch)
            return sum(getattr(module.loss_config, name) * term for name, term in terms.items())

    return module.to(device).train(), loss


def gru_training_flops(module, batch: dict) -> int:
    """The MRN's GRU products per step (forward, and backward as twice forward)."""
    from mmar.bench.online import gru_flops

    model = getattr(module, "model", None)
    if model is None or not hasattr(model, "gru"):
        return 0
    clips, frames = batch["pred6d"].shape[:2]
    return 3 * clips * gru_flops(model.gru, frames)


def throughput(
    stage: str, batch_size: int, precision: str, warmup: int, steps: int, device,
    compiled: bool = False,
):  # fmt: skip
    from mmar.bench.reference import BATCH as REFERENCE_BATCH
    from mmar.bench.reference import autocast
    from mmar.bench.reference import calls as reference_calls
    from mmar.data.datamodule import START

    module, loss = build(stage, device)
    if compiled and module.not_compilable:
        return {"batch": batch_size, "precision": precision, "skipped": module.not_compilable}
    lightning = LIGHTNING[precision]  # as training builds it (fused AdamW under bf16)
    optimizer = build_optimizer(module.config["optim"], module.parameter_groups(), lightning)
    frames = CLIP_FRAMES if stage == "refiner" else module.window
    batch = random_batch(batch_size, frames, device)
    if hasattr(module, "fill_tokens"):  # MAN's target tokens, encoded before training as fit does
        rows = batch["targets"].flatten(0, 1).cpu().numpy()
        starts = torch.arange(batch_size) * frames
        module.fill_tokens(rows, starts.numpy())
        batch[START] = starts.to(device)

    def step() -> None:
        with autocast(precision, torch.device(device)):
            value = loss(batch)
        optimizer.zero_grad(set_to_none=True)
        value.backward()
        optimizer.step()

    step_flops = flops(step) + gru_training_flops(module, batch)  # eager: the counter sees aten
    if compiled:
        module.export().compile()  # as mmar.pipeline.train_stage does for fit.compile
    # The reference in this precision and in float32 (the release's bound goes through it), timed
    # in turn with the steps.
    calls = {"step": step} | {
        name: call for name, call in reference_calls(device).items()
        if name in (f"reference_{precision}", "reference_fp32")
    }  # fmt: skip
    timed = interleaved_seconds(calls, max(warmup, 1 if compiled else 0), steps, device)
    seconds = timed["step"]
    result = {
        "batch": batch_size, "frames": frames, "precision": precision, "step_seconds": seconds,
        "windows_per_second": batch_size / seconds, "flops_per_step": step_flops,
        "flops_per_window": step_flops / batch_size,
        **interleaved(
            efficiency(step_flops / batch_size, batch_size / seconds, precision, device), timed
        ),
        "reference_fp32_windows_per_second_interleaved": REFERENCE_BATCH / timed["reference_fp32"],
    }  # fmt: skip
    if stage == "refiner":
        result["frames_per_second"] = batch_size * frames / seconds
    fixed = module.config.get("fit", {}).get("precision")  # the release's tokenizer: float32
    if fixed is not None:
        result["stage_precision"] = {v: k for k, v in LIGHTNING.items()}.get(fixed, fixed)
    return result


def targets(measured: dict, device) -> dict:
    """Per stage and batch: the chosen precision, its efficiency, and where bf16 is the faster its
    windows/s over the release's (through the reference's float32 windows/s); both against the
    reference timed in the same rotation where it was. The chosen precision is the one training
    uses: what the stage's section fixes (``stage_precision``: the release's tokenizer trains in
    float32 under any trainer), else the faster measured (what ``precision=auto`` picks)."""
    reference = reference_figures(str(device))["fp32"]["windows_per_second"]
    groups: dict[str, dict[str, dict]] = {}
    for key, figures in measured.items():
        if "skipped" in figures:
            continue
        stage_batch, _, precision = key.rpartition("/")
        groups.setdefault(stage_batch, {})[precision] = figures
    checks = {}
    for stage_batch, runs in groups.items():
        faster = max(runs, key=lambda p: runs[p]["windows_per_second"])
        fixed = {f["stage_precision"] for f in runs.values() if "stage_precision" in f}
        chosen = fixed.pop() if len(fixed) == 1 and fixed <= runs.keys() else faster
        value = runs[chosen].get("efficiency_interleaved", runs[chosen]["efficiency"])
        checks[f"efficiency/{stage_batch}"] = {
            "precision": chosen, "value": value, "met": value >= TARGETS["efficiency"]
        }  # fmt: skip
        release = TARGETS["release_vs_reference_fp32"].get(stage_batch.split("/")[0])
        if faster == "bf16" and release is not None:
            fp32 = runs[faster].get("reference_fp32_windows_per_second_interleaved", reference)
            ratio = runs[faster]["windows_per_second"] / fp32 / release
            checks[f"bf16_over_release/{stage_batch}"] = {
                "value": ratio, "met": ratio >= TARGETS["bf16_over_release"]
            }  # fmt: skip
    return checks


def run(args: argparse.Namespace) -> dict:
    from mmar.allocator import retain_freed_memory

    torch.set_num_threads(args.threads)
    retained = retain_freed_memory()  # as training does (mmar.training.fit_stage)
    results = {}
    for stage in args.stages:
        for batch in args.batches:
            size = RELEASED_BATCH[stage] if batch == "released" else int(batch)
            for precision in args.precisions:
                key = f"{stage}/batch{size}/{precision}"
                results[key] = throughput(
                    stage, size, precision, args.warmup, args.steps, args.device, args.compile
                )
    record = {
        "device": args.device, "threads": args.threads, "warmup": args.warmup,
        "steps": args.steps, "released_batch": RELEASED_BATCH, "retain_freed_memory": retained,
        "compiled": args.compile, "steps_measured": results,
        **peak_rss_mb(),
    }  # fmt: skip
    checks = targets(results, args.device)
    return {**record, "targets": checks, "ok": all(c["met"] for c in checks.values())}
