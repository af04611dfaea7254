"""``mmar tables``: the paper's tables rebuilt from ``results/runs/``, beside the published numbers.

Each record is mapped to a *setting* from ``data.name`` (``amass_s1`` -> s1, ``amass_s2`` -> s2,
``amass_s3`` -> s3, ``gorp``; any other data, the embedded synthetic set included, is a setting of
its own and never pooled with AMASS) and to a *method* from ``meta.model`` x ``meta.ablation``.
The seeds of one (setting, method) are averaged, mean ± sample std, when they are one experiment up
to the seed (the records' comparability key: the same resolved config but for seed, paths and
logging); a rerun of the same seed replaces the older record. Other experiments or protocols get
tables of their own (``<table>_<setting>_<experiment>``); failed runs are in no table (``--failed``
lists them). A table lists the paper's rows in the paper's order with ours under the
matching row, and the difference (ours − paper) only where the setting is the one the paper reports
that table on. Jitter stays m/s^3 in the records; here it is divided by 100, the paper's unit.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mmar.paths import REPO_ROOT, RESULTS_DIR
from mmar.tables.build import one_line, plan
from mmar.tables.inputs import read_bench, read_paper, read_records, records_frame
from mmar.tables.render import write_tables
from mmar.tables.specs import SPECS, method_name, setting_of

__all__ = ["SPECS", "cli", "method_name", "setting_of"]


def _shown(path: Path) -> str:
    """A path as the index shows it: relative to the repository when inside it (the index is
    shipped, so it must not carry one machine's absolute paths)."""
    try:
        return str(path.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def cli(argv: list[str]) -> int:
    """``mmar tables [--runs DIR] [--out DIR] [--paper CSV] [--bench JSON]``."""
    parser = argparse.ArgumentParser(prog="mmar tables", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, default=RESULTS_DIR / "runs", help="records folder")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "tables", help="tables folder")
    parser.add_argument("--paper", type=Path, default=RESULTS_DIR / "paper" / "paper_results.csv")
    bench_dir = RESULTS_DIR / "bench"
    parser.add_argument("--bench", type=Path, nargs="*",
                        default=[bench_dir / "generator.json", bench_dir / "sage.json"],
                        help="mmar bench generator / sage JSON for the efficiency table (those present)")  # fmt: skip
    parser.add_argument("--failed", action="store_true",
                        help="list the failed runs (never in a table) and write nothing")  # fmt: skip
    args = parser.parse_args(argv)
    try:
        paper = read_paper(args.paper)
        benches = {b["method"]: b for b in map(read_bench, args.bench) if b is not None}
        records, skipped = read_records(args.runs)
        frame = records_frame(records)
    except ValueError as err:
        print(f"mmar tables: {err}", file=sys.stderr)
        return 2
    for warning in skipped:
        print(f"mmar tables: warning: {warning}", file=sys.stderr)
    if frame.empty:
        print(f"mmar tables: no usable results records in {args.runs} ({len(records)} found); "
              "run `python train.py` or `mmar evaluate` first. Nothing written.")  # fmt: skip
        return 0
    failed = frame[frame["status"] != "ok"]
    if args.failed:
        for r in failed.itertuples():
            print(f"{r.id}  {r.setting}  {r.method}  seed {r.seed}: {one_line(r.error)}")
        print(f"mmar tables: {len(failed)} failed of {len(records)} records in {args.runs}")
        return 0
    summary = (f"From {len(records)} records in {_shown(args.runs)}: {len(frame) - len(failed)} ok in the "
               f"tables, {len(failed)} failed, {len(records) - len(frame)} skipped (reruns "
               f"replaced, other kinds, ground truth); paper numbers from {_shown(args.paper)}.")  # fmt: skip
    if skipped:
        summary += f" {len(skipped)} unusable files skipped (named by `mmar tables` on stderr)."
    tables = plan(frame, paper, benches)
    try:
        index = write_tables(tables, args.out, summary, failed)
    except ValueError as err:  # a table file that would land outside --out (a planted link)
        print(f"mmar tables: {err}", file=sys.stderr)
        return 2
    print(f"mmar tables: {summary}")
    for table in tables:
        ours = ", ".join(f"{m} (n={n})" for m, n in table.counts.items()) or "paper only"
        print(f"  {table.stem:<22} {ours}")
    print(f"written: {len(tables)} tables (.md, .tex) and {index}")
    return 0
