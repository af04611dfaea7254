"""``mmar evaluate``: score a baseline, or a config's trained (or imported) stages, on a prepared
split with the published protocol, and write a results record."""

from __future__ import annotations

import argparse
from pathlib import Path

from mmar.eval.evaluate import GT_ROTATIONS, Evaluator
from mmar.eval.metrics import DEFINITIONS
from mmar.eval.protocol import BATCH_WINDOWS, PROTOCOLS

TRAINED = "trained"  # mmar evaluate --predictor trained: the config's own stages


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    from mmar.eval.baselines import PREDICTORS
    from mmar.results import RUNS_DIR

    parser = argparse.ArgumentParser(
        prog="mmar evaluate",
        description="Evaluate a predictor on a prepared protocol and write a results record.",
    )
    parser.add_argument(
        "overrides",
        nargs="*",
        help="Hydra overrides, e.g. data=amass_s1 data.amass_root=/data/AMASS",
    )
    parser.add_argument(
        "--predictor",
        choices=[*PREDICTORS, TRAINED],
        default="mean_pose",
        help=f"a baseline, or {TRAINED!r}: the config's trained stages (weights=official: the "
        "imported release), never training any",
    )
    parser.add_argument("--protocol", choices=PROTOCOLS, default="online")
    parser.add_argument("--gt-rotations", choices=GT_ROTATIONS, default="raw")
    parser.add_argument("--split", default="test")
    parser.add_argument("--max-sequences", type=_positive, default=None)
    parser.add_argument("--batch-windows", type=_positive, default=BATCH_WINDOWS)
    parser.add_argument("--out", type=Path, default=RUNS_DIR, help="folder for the record")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def cli(argv: list[str]) -> int:
    """``mmar evaluate [hydra overrides] [--predictor mean_pose|ground_truth|trained] ...``."""
    from mmar.config import compose
    from mmar.data.prepare import prepare
    from mmar.eval.baselines import build_predictor
    from mmar.results import new_record, write_record
    from mmar.utils import plain

    args = _parser().parse_intermixed_args(argv)
    cfg = compose("train", args.overrides)
    store = prepare(
        cfg.data, cfg.paths.cache_dir, cfg.prepare.workers, progress=not args.no_progress
    )
    if args.predictor == TRAINED:
        from mmar.pipeline import trained_predictor

        predictor, refiner = trained_predictor(cfg, store)
        trained = {
            "meta": plain(cfg.meta),
            "seed": int(cfg.seed),
            "eval": plain(cfg.eval),
        }
    else:
        predictor, refiner, trained = build_predictor(args.predictor, store), None, {}
    evaluator = Evaluator(
        predictor, refiner, protocol=args.protocol, window=cfg.data.window,
        batch_windows=args.batch_windows, fps=cfg.data.fps, gt_rotations=args.gt_rotations,
    )  # fmt: skip
    result = evaluator.evaluate(store.split(args.split), args.max_sequences, not args.no_progress)
    m = store.manifest
    record = new_record(
        "evaluate", label=f"{args.predictor}-{m['name']}-{args.protocol}",
        predictor=args.predictor, protocol=args.protocol, gt_rotations=args.gt_rotations,
        split=args.split, window=evaluator.window, frames=result.frames,
        data={"name": m["name"], "protocol": m["protocol"], "variant": m["variant"],
              "counts": m["counts"], "store": str(store.path)},
        metrics=result.metrics, per_sequence=result.per_sequence.to_dict("records"),
        seconds=result.seconds, **trained,
    )  # fmt: skip
    path = write_record(record, args.out)
    sequences = len(result.per_sequence)
    print(f"{args.predictor}, {args.protocol}: {m['name']}/{args.split}, {sequences} sequences")
    print(f"  {result.frames} frames in {result.seconds:.2f} s")
    for name, value in result.metrics.items():
        print(f"  {name:<11} {value:>12.4f}  {DEFINITIONS[name].unit}")
    print(f"record: {path}")
    return 0
