"""``mmar evaluate``: score a baseline, or a config's trained (or imported) stages, on a prepared
split with the published protocol, and write a results record.

``--samples N`` (N >= 2, a trained model) also draws N reconstructions of every sequence and adds
the record's ``multimodality`` block (docs/multimodality.md); the published metrics stay those of
the configured decoding. ``--save-samples DIR`` writes the draws as AMASS-format npz, for
``mmar visualize --compare DIR/.../sample_*.npz DIR/.../gt.npz``."""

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
    parser.add_argument(
        "--samples", type=_positive, default=None, metavar="N",
        help="N >= 2: also draw N reconstructions per sequence (a trained model; sample decoding "
        "at eval.sampling.taus, SAGE: fresh noise) and score their diversity; default eval.samples",
    )  # fmt: skip
    parser.add_argument(
        "--save-samples", type=Path, default=None, metavar="DIR",
        help="with --samples: write each sequence's draws and ground truth as AMASS-format npz",
    )  # fmt: skip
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

    parser = _parser()
    args = parser.parse_intermixed_args(argv)
    samples = [f"eval.samples={args.samples}"] if args.samples is not None else []
    cfg = compose("train", [*args.overrides, *samples])
    draws = _wants_draws(parser, args, cfg)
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
    split = store.split(args.split)
    result = evaluator.evaluate(split, args.max_sequences, not args.no_progress)
    if draws:
        from mmar.families import get_family

        trained["multimodality"] = get_family(cfg.family).multimodality(
            predictor, evaluator, split, cfg, args.max_sequences, not args.no_progress,
            args.save_samples,
        )  # fmt: skip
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
    if draws:
        _print_draws(trained["multimodality"], args.save_samples)
    print(f"record: {path}")
    return 0


def _wants_draws(parser: argparse.ArgumentParser, args, cfg) -> bool:
    """Whether to draw (eval.samples >= 2); a baseline is deterministic and has no sampler."""
    from mmar.eval.sampling import check_samples

    try:
        draws = check_samples(cfg.eval.samples)
    except ValueError as error:
        parser.error(str(error))
    if draws and args.predictor != TRAINED:
        parser.error(f"--samples {cfg.eval.samples}: the {args.predictor} baseline draws nothing; "
                     f"sampling needs --predictor {TRAINED}")  # fmt: skip
    if args.save_samples is not None and not draws:
        parser.error("--save-samples needs --samples N with N >= 2")
    return draws


def _print_draws(block: dict, save_dir: Path | None) -> None:
    """Per sampler: MPJPE mean and best-of-N, lower-body APD, token diversity per scale."""
    print(f"  {block['samples']} samples per sequence (seeds from {block['seed']}):")
    for entry in block["draws"]:
        settings = ", ".join(f"{k} {v}" for k, v in entry["settings"].items())
        mpjpe, apd = entry["metrics"]["mpjpe"], entry["apd"]
        line = (f"    {settings}: MPJPE {mpjpe['mean']:.4f} (best {mpjpe['best']:.4f}) cm, "
                f"APD {apd['all']:.4f} (lower {apd['lower']:.4f}) cm")  # fmt: skip
        if entry["tokens"]:
            shares = " / ".join(f"{100 * v:.1f}" for v in entry["tokens"]["differ"])
            line += f", tokens differing {shares} % (scales {entry['tokens']['scales']})"
        print(line)
    if save_dir is not None:
        print(f"  draws as npz: {save_dir}/<settings>/<sequence>/sample_<s>.npz, gt.npz")
