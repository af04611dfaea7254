"""Motion statistics of the embedded synthetic set beside real mocap clips (docs/synthetic.md).

Writes every take's and every clip's statistics and the comparison with its band; prints the
comparison as the Markdown table docs/synthetic.md shows. Exits non-zero when a median is outside.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import asdict
from pathlib import Path

from mmar.paths import REPO_ROOT


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--clips", type=Path, default=REPO_ROOT.parent / "shared" / "mocap" / "cmu",
        help="folder of BVH clips (CMU MotionBuilder-friendly conversion; default: ../shared/mocap/cmu)",
    )  # fmt: skip
    parser.add_argument("--split", choices=["train", "test", "all"], default="all")


def markdown(comparison) -> str:
    """The comparison as a Markdown table (three significant figures)."""
    rows = [
        "| statistic | unit | synthetic median (p10-p90) | clips median (min-max) | band | within |"
    ]
    rows.append("|---|---|--:|--:|--:|:-:|")
    for name, r in comparison.iterrows():
        rows.append(
            f"| {name} | {r.unit} | {r.set_median:.3g} ({r.set_p10:.3g}-{r.set_p90:.3g}) "
            f"| {r.clips_median:.3g} ({r.clips_min:.3g}-{r.clips_max:.3g}) "
            f"| {r.band_low:.3g}-{r.band_high:.3g} | {'yes' if r.within else '**no**'} |"
        )
    return "\n".join(rows)


def run(args: argparse.Namespace) -> dict:
    from mmar.config import compose
    from mmar.data.amass import load_sequence
    from mmar.data.synthetic import SyntheticConfig, write_synthetic_amass
    from mmar.eval import motion_statistics as ms

    config = SyntheticConfig(**dict(compose("train", []).data.synthetic))
    with tempfile.TemporaryDirectory() as root:
        lists = write_synthetic_amass(root, config)
        paths = lists["train"] + lists["test"] if args.split == "all" else lists[args.split]
        takes = {path: load_sequence(Path(root) / path).at_60fps() for path in paths}
    synthetic = ms.table((path, s.poses, s.trans) for path, s in takes.items())
    clips = ms.table(ms.cmu_clips(args.clips))
    comparison = ms.compare(synthetic, clips)
    print(markdown(comparison))
    return {
        "synthetic": asdict(config) | {"split": args.split, "takes": len(synthetic)},
        "clips": str(args.clips.name),
        "comparison": comparison.to_dict(orient="index"),
        "clip_statistics": clips.to_dict(orient="index"),
        "synthetic_statistics": synthetic.to_dict(orient="index"),
        "ok": bool(comparison["within"].all()),
    }
