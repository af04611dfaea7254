"""``mmar tables``: the paper's tables rebuilt from ``results/runs/``, beside the published numbers.

Each record is mapped to a *setting* from ``data.name`` (``amass_s1`` -> s1, ``amass_s2`` -> s2,
``amass_s3`` -> s3, ``gorp``; any other data, the embedded synthetic set included, is a setting of
its own and never pooled with AMASS) and to a *method* from ``meta.model`` x ``meta.ablation``.
The seeds of one (setting, method) are averaged, mean ± sample std; a rerun of the same seed
replaces the older record. A table lists the paper's rows in the paper's order with ours under the
matching row, and the difference (ours − paper) only where the setting is the one the paper reports
that table on. Jitter stays m/s^3 in the records; here it is divided by 100, the paper's unit.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from mmar.data.protocols import PAPER_SETTINGS
from mmar.paths import RESULTS_DIR
from mmar.results import load_records
from mmar.utils import atomic_write

SETTING_LABELS = {
    "s1": "AMASS S1 (head and hand trackers)",
    "s2": "AMASS S2 (head, hands and pelvis)",
    "s3": "AMASS S3",
    "gorp": "GORP (motion-controller subset)",
    "synthetic": "the embedded synthetic motion set",
    "cmu": "CMU BVH mocap retargeted to SMPL (not AMASS's CMU fits)",
}
# CSV column -> (record metric, label with unit), in the paper's order.
COLUMNS = {
    "MPJRE": ("mpjre", "MPJRE [deg]"),
    "MPJPE": ("mpjpe", "MPJPE [cm]"),
    "MPJVE": ("mpjve", "MPJVE [cm/s]"),
    "HandPE": ("hand_pe", "Hand PE [cm]"),
    "UpperPE": ("upper_pe", "Upper PE [cm]"),
    "LowerPE": ("lower_pe", "Lower PE [cm]"),
    "RootPE": ("root_pe", "Root PE [cm]"),
    "Jitter": ("jitter", "Jitter [10^2 m/s^3]"),
    "Params_M": (None, "Params [M]"),
    "GFLOPs": (None, "GFLOPs"),
    "FPS": (None, "FPS"),
}
ABLATIONS = {
    "none": "MotionMAR",
    "no_mrn": "MotionMAR w/o MRN",
    "no_sac": "MotionMAR w/o SAC",
    "no_tmt": "MotionMAR w/o TMT",
    "two_scales": "MotionMAR (Two Scales)",
    "four_scales": "MotionMAR (Four Scales)",
    "spatial": "MotionMAR (Spatial)",
    "causal_gru": "MotionMAR (causal GRU)",
    "continuous_ae": "MotionMAR (continuous AE)",
    "geodesic_loss": "MotionMAR (geodesic loss)",
    "raw_multiscale": "MotionMAR (raw multi-scale)",
}
MODELS = {
    ("sage", "none"): "SAGE",
    ("sage", "sage_tmt"): "SAGE (TMT)",
    ("sage_tmt", "none"): "SAGE (TMT)",
    ("motionmar_appendix", "none"): "MotionMAR (appendix MAN)",
    ("motionmar_appendix", "appendix_man"): "MotionMAR (appendix MAN)",  # sweeps/appendix
    ("motionmar_official", "none"): "MotionMAR (official weights)",  # weights=official
}
# Our methods scored against a paper row of another name: they sit under it, with its Δ.
REPRODUCES = {"MotionMAR (official weights)": "MotionMAR"}
BASELINES = {"mean_pose": "Mean pose"}
NOT_METHODS = {"ground_truth"}  # scores 0 by construction: a check of the protocol, not a method


@dataclass(frozen=True)
class Spec:
    """One paper table: our methods it shows (paper order) and the CSV rows it sits beside."""

    name: str
    title: str
    methods: tuple[str, ...]
    paper: str
    paper_methods: tuple[str, ...] | None = None  # None: every row of the CSV table
    triggers: tuple[str, ...] = ()  # a setting with one of these gets the table; () = non-MotionMAR

    @property
    def wanted(self) -> tuple[str, ...]:
        return self.triggers or tuple(m for m in self.methods if m != "MotionMAR")


def _ablations(*names: str) -> tuple[str, ...]:
    return tuple(ABLATIONS[n] for n in names)


SPECS = (
    Spec("ablation", "Ablation", _ablations("no_mrn", "no_sac", "no_tmt", "none"), "ablation"),
    Spec("scales", "Temporal scales", _ablations("two_scales", "none", "four_scales"), "scales"),
    Spec("spatial", "Spatial hierarchy", _ablations("spatial", "none"), "spatial"),
    Spec("sage_tmt", "SAGE with TMT", ("SAGE", "SAGE (TMT)", "MotionMAR"), "sage_tmt",
         triggers=("SAGE (TMT)",)),
    Spec("appendix", "Appendix variants",
         (*_ablations("causal_gru", "continuous_ae", "geodesic_loss", "raw_multiscale"),
          "MotionMAR (appendix MAN)", "MotionMAR"), "ablation", paper_methods=("MotionMAR",)),
    Spec("efficiency", "Efficiency", ("SAGE", "MotionMAR"), "efficiency",
         triggers=("SAGE", "MotionMAR")),
)  # fmt: skip
MAIN = Spec("main", "Main comparison", (), "")
# Only in their own tables: the main comparison of an AMASS setting keeps to the paper's methods.
VARIANTS = {m for spec in SPECS if spec.name != "efficiency" for m in spec.wanted}


def method_name(model: str | None, ablation: str | None) -> str:
    """The table label of (meta.model, meta.ablation); an unknown pair gets a readable one."""
    model, ablation = model or "unknown model", ablation or "none"
    if model == "motionmar" and ablation in ABLATIONS:
        return ABLATIONS[ablation]
    if (model, ablation) in MODELS:
        return MODELS[model, ablation]
    base = ABLATIONS["none"] if model == "motionmar" else MODELS.get((model, "none"), model)
    return base if ablation == "none" else f"{base} [{ablation}]"


def model_label(meta: Mapping) -> str:
    """A trained model's method: its model and ablation, and its recipe when not the release's."""
    method = method_name(meta.get("model"), meta.get("ablation"))
    recipe = meta.get("recipe") or "release"
    return method if recipe == "release" else f"{method} ({recipe} recipe)"


def setting_of(data: Mapping) -> str:
    """s1/s2/s3/gorp for the paper's data; other data apart, synthetic under an AMASS name too."""
    name = data.get("name") or "unknown"
    if data.get("synthetic") or data.get("source") == "synthetic":
        name = f"{name}-synthetic" if name in PAPER_SETTINGS else name
        return f"{name}+pelvis" if _tracks_pelvis(data) else name  # S2-like, kept apart
    return PAPER_SETTINGS.get(name, name)


def _tracks_pelvis(data: Mapping) -> bool:
    tracked = data.get("tracked_joints")
    return isinstance(tracked, list) and 0 in tracked


def describe(record: Mapping) -> dict | None:
    """A record as one row: setting, method, seed and values in the paper's units (None: skip)."""
    if record["kind"] == "train":
        method = model_label(record.get("meta") or {})
    elif record["kind"] == "evaluate":
        predictor = record.get("predictor") or "unknown predictor"
        if predictor in NOT_METHODS or record.get("split", "test") != "test":
            return None
        protocol = record.get("protocol", "online")
        if predictor == "trained":  # mmar evaluate --predictor trained: a model's own label
            label = model_label(record.get("meta") or {})
            method = label if protocol == "online" else f"{label} ({protocol})"
        else:
            label = BASELINES.get(predictor, predictor.replace("_", " ").capitalize())
            method = f"{label} (ours{'' if protocol == 'online' else f', {protocol}'})"
    else:
        return None
    data = record.get("data") or (record.get("config") or {}).get("data") or {}
    seed = record.get("seed")
    row = {
        "id": record["id"], "status": record.get("status", "ok"), "setting": setting_of(data),
        "method": method, "seed": "none" if seed is None else str(seed),
        "error": record.get("error", ""),
    }  # fmt: skip
    tracked = data.get("tracked_joints")  # a failed run's unresolved config may hold a string
    row["trackers"] = len(tracked) if isinstance(tracked, list) else 0
    if row["status"] != "ok":
        return row
    metrics = record.get("metrics")
    if not isinstance(metrics, Mapping) or not metrics:
        raise ValueError(f"{record.get('path') or record['id']}: status 'ok' but no metrics")
    for column, (key, _) in COLUMNS.items():
        value = metrics.get(key) if key else None
        row[column] = math.nan if value is None else float(value) / (100 if key == "jitter" else 1)
    counted = (record.get("parameters") or {}).get("counted")
    row["Params_M"] = counted / 1e6 if counted else math.nan
    return row


def records_frame(records: list[Mapping]) -> pd.DataFrame:
    """Every usable record; an ok rerun of a (setting, method, seed) replaces the older one."""
    columns = ["id", "status", "setting", "method", "seed", "error", "trackers", *COLUMNS]
    frame = pd.DataFrame([r for r in map(describe, records) if r is not None], columns=columns)
    ok = frame[frame["status"] == "ok"]
    latest = ~ok.duplicated(["setting", "method", "seed"], keep="last")
    return pd.concat([ok[latest], frame[frame["status"] != "ok"]], ignore_index=True)


def read_paper(path: Path) -> pd.DataFrame:
    """The paper's CSV as text, so every published number is printed as published."""
    if not Path(path).is_file():
        raise ValueError(f"{path}: the paper's numbers are missing (results/paper/README.md)")
    paper = pd.read_csv(path, dtype=str, keep_default_na=False)
    missing = {"table", "method", *COLUMNS} - set(paper.columns)
    if missing:
        raise ValueError(f"{path}: not the paper's results CSV (no columns {sorted(missing)})")
    return paper


# `mmar bench <name>` -> (the method it measures, what its GFLOPs count, its (FLOPs, timings))
BENCHES = {
    "generator": ("MotionMAR", "MAN + decoder, the released S1 preset, soft decoding",
                  lambda b: (b["soft"]["flops_per_window"]["man_plus_decoder"], b["soft"]["timing"])),
    "sage": ("SAGE", "both denoisers (DDIM, 5 steps each) + decoder, the published preset",
             lambda b: (b["flops_per_window"]["predictor"], b["timing"])),
}  # fmt: skip


def read_bench(path: Path) -> dict | None:
    """GFLOPs and FPS of a method's preset from ``mmar bench generator`` or ``mmar bench sage``."""
    if not Path(path).is_file():
        return None
    try:
        bench = json.loads(Path(path).read_text())
        kind = bench.get("benchmark", "generator")
        method, what, figures = BENCHES[kind]
        flops, timing = figures(bench)
        batch = min(timing, key=int)  # batch 1: one window per output frame, as when streaming
        fps = float(timing[batch]["windows_per_second"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        known = " or ".join(f"`mmar bench {k}`" for k in BENCHES)
        raise ValueError(f"{path}: not a {known} result ({err!r})") from err
    device = bench.get("device") or bench.get("machine", {}).get("device", "unknown device")
    if device == "cpu":
        device = f"CPU, {bench.get('threads', '?')} threads"
    return {"method": method, "what": what, "GFLOPs": flops / 1e9, "FPS": fps, "device": device,
            "batch": batch, "name": kind}  # fmt: skip


@dataclass
class Table:
    name: str
    setting: str
    title: str
    columns: list[str]  # CSV column names; the header adds "Method" and the row kind
    rows: list[list[str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # ours: method -> seeds

    @property
    def stem(self) -> str:
        return f"{self.name}_{self.setting}"


def _fmt(mean: float, std: float = math.nan) -> str:
    if pd.isna(mean):
        return "–"
    return f"{mean:.2f}" if pd.isna(std) else f"{mean:.2f} ± {std:.2f}"


def _delta(paper: str, ours: float) -> str:
    return "–" if not paper or pd.isna(ours) else f"{ours - float(paper):+.2f}"


def _scope(spec: Spec, setting: str, frame: pd.DataFrame) -> tuple[str, pd.DataFrame, bool]:
    """The CSV table to sit beside, our records that belong in it, and whether Δ is meaningful."""
    own = setting in PAPER_SETTINGS.values()
    here = frame[frame["setting"] == setting]
    if spec is not MAIN:  # the paper reports every table but the main comparisons on S1
        return spec.paper, here[here["method"].isin(spec.methods)], setting == "s1"
    if own:
        return setting, here[~here["method"].isin(VARIANTS)], True
    four = (here["trackers"] == 4).any()
    return "gorp" if "gorp" in setting else "s2" if four else "s1", here, False


def build_table(
    spec: Spec, setting: str, frame: pd.DataFrame, paper: pd.DataFrame, benches: dict | None = None
) -> Table:
    """One paper table for one setting: the paper's rows, ours under them (mean ± std) and Δ."""
    source, here, compare = _scope(spec, setting, frame)
    published = paper[paper["table"] == source]
    if spec.paper_methods is not None:
        published = published[published["method"].isin(spec.paper_methods)]
    columns = [c for c in COLUMNS if published[c].ne("").any()]
    groups = here[here["status"] == "ok"].groupby("method", sort=False)
    means, stds, sizes = groups[columns].mean(), groups[columns].std(), groups.size()
    benches = (benches or {}) if spec.name == "efficiency" else {}  # rows of their own
    by_paper = {row["method"]: row for _, row in published.iterrows()}
    rank = {m: i for i, m in enumerate(spec.methods)}
    ours_only = sorted(
        (m for m in sizes.index if m not in by_paper and REPRODUCES.get(m) not in by_paper),
        key=lambda m: rank.get(m, 99),
    )
    title = f"{spec.title} — {SETTING_LABELS.get(setting, f'data {setting!r}')}"
    table = Table(spec.name, setting, title, columns, counts={m: int(n) for m, n in sizes.items()})
    order = [*by_paper, *ours_only]
    for ours_method, paper_method in REPRODUCES.items():
        if paper_method in order and ours_method in sizes.index:
            order.insert(order.index(paper_method) + 1, ours_method)
    for method in order:
        row = by_paper.get(method)
        if row is not None:
            table.rows.append([method, "paper", *(row[c] or "–" for c in columns)])
        else:  # compared with the paper row it reproduces, if the table has it
            row = by_paper.get(REPRODUCES.get(method))
        ours = pd.Series(math.nan, index=columns)
        if method in sizes.index:
            ours = means.loc[method]
            cells = [_fmt(ours[c], stds.loc[method, c]) for c in columns]
            table.rows.append([method, f"ours, n={sizes[method]}", *cells])
        if method in benches:
            bench = benches[method]
            measured = pd.Series({c: bench.get(c) for c in columns}, dtype=float)
            table.rows.append([method, f"bench, {bench['device']}", *map(_fmt, measured)])
            ours = ours.fillna(measured)
        if compare and row is not None and ours.notna().any():
            # FPS measured on another device than the paper's RTX 4090: no meaningful difference.
            deltas = [_delta(row[c], ours[c]) if c != "FPS" else "–" for c in columns]
            table.rows.append([method, "Δ ours − paper", *deltas])
    table.notes = _notes(setting, source, columns, compare, list(benches.values()))
    for r in here[here["status"] != "ok"].itertuples():
        error = _one_line(r.error)
        table.notes.append(f"Failed, not in the table: {r.id} ({r.method}, seed {r.seed}): {error}")
    return table


def _one_line(text: str, limit: int = 160) -> str:
    text = " ".join(str(text or "no error recorded").split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _notes(setting: str, source: str, columns: list, compare: bool, benches: list) -> list[str]:
    if setting not in PAPER_SETTINGS.values():
        label = SETTING_LABELS.get(setting, f"data {setting!r}")
        scope = (f"Ours come from {label}: NOT comparable with the paper's AMASS numbers "
                 f"(its table '{source}'), shown for reference only, without Δ.")  # fmt: skip
    elif compare:
        scope = "Δ = ours − paper."
    else:
        scope = "The paper reports this table on S1: its numbers are for reference, without Δ."
    notes = [scope, "Ours: mean ± sample std over n seeds (one seed: its value)."]
    if "Jitter" in columns:
        notes.append("Jitter: ours (m/s^3, as the reference code prints it) ÷ 100 = 10^2 m/s^3.")
    if "Params_M" in columns:
        notes.append("Params: MotionMAR's MAN with SAC + MRN (the tokenizer not counted, as in the "
                     "paper); SAGE's five networks, its VQ-VAEs included.")  # fmt: skip
    for bench in benches:
        notes.append(
            f"bench ({bench['method']}): mmar bench {bench['name']}; GFLOPs per window of {bench['what']}"
            f" (2 FLOPs per multiply-add); FPS = windows/s at batch {bench['batch']} on "
            f"{bench['device']}, not the paper's RTX 4090 (no Δ)."
        )
    if not benches and "FPS" in columns:
        measured = ", ".join(c for c in ("GFLOPs", "FPS") if c in columns)
        notes.append(
            f"{measured}: not per run; `mmar bench generator` / `sage` measure the presets."
        )
    return notes


def plan(frame: pd.DataFrame, paper: pd.DataFrame, benches: dict | None = None) -> list[Table]:
    """Every table the records call for: per setting the main comparison, then each paper table
    with a record of a method of its own (a failed one too, so a sweep's gap shows; not for the
    efficiency table, which a failed run has nothing to add to)."""
    order = {s: i for i, s in enumerate(PAPER_SETTINGS.values())}
    settings = sorted(set(frame["setting"]), key=lambda s: (order.get(s, len(order)), s))
    tables = []
    for setting in settings:
        here = frame[frame["setting"] == setting]
        every, ok = set(here["method"]), set(here.loc[here["status"] == "ok", "method"])
        specs = [
            MAIN,
            *(s for s in SPECS if set(s.wanted) & (ok if s.name == "efficiency" else every)),
        ]
        tables += [build_table(spec, setting, frame, paper, benches) for spec in specs]
    return tables


def _header(table: Table) -> list[str]:
    return ["Method", "", *(COLUMNS[c][1] for c in table.columns)]


def to_markdown(table: Table) -> str:
    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    rule = "|" + "|".join([":--", ":--", *["--:"] * len(table.columns)]) + "|"
    body = [line(_header(table)), rule, *map(line, table.rows)]
    return "\n".join([f"# {table.title}", "", *body, "", *(f"- {n}" for n in table.notes)]) + "\n"


_TEX = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
        "~": r"\textasciitilde{}", "\\": r"\textbackslash{}", "±": r"$\pm$", "Δ": r"$\Delta$",
        "−": "$-$", "–": "--", "—": "---", "÷": r"$\div$", "…": r"\ldots{}"}  # fmt: skip


def tex(text: str) -> str:
    """Plain text as LaTeX; ``x^2`` becomes a superscript."""
    escaped = "".join(_TEX.get(ch, ch) for ch in text)
    escaped = re.sub(r"(?<![\w.])-(?=\d)", "$-$", escaped)  # a negative number, not a hyphen
    return re.sub(r"\^(\w+)", r"$^{\1}$", escaped)


def to_latex(table: Table) -> str:
    """A ``table`` float with a booktabs ``tabular`` (needs ``\\usepackage{booktabs}``)."""

    def line(cells: list[str]) -> str:
        return " & ".join(map(tex, cells)) + r" \\"

    notes = r" \\ ".join(map(tex, table.notes))
    return "\n".join([
        r"\begin{table}[t]", r"\centering", rf"\caption{{{tex(table.title)}}}",
        rf"\label{{tab:{table.stem}}}", rf"\begin{{tabular}}{{ll{'r' * len(table.columns)}}}",
        r"\toprule", line(_header(table)), r"\midrule", *map(line, table.rows), r"\bottomrule",
        r"\end{tabular}", "", rf"{{\footnotesize {notes}\par}}", r"\end{table}", "",
    ])  # fmt: skip


def _write(path: Path, text: str) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(text)


def write_tables(tables: list[Table], out: Path, summary: str, failed: pd.DataFrame) -> Path:
    """Every table as ``<table>_<setting>.md`` and ``.tex``, and the index ``README.md``."""
    lines = [
        "# Tables",
        "",
        summary,
        "",
        "| table | setting | ours (seeds) | files |",
        "|---|---|---|---|",
    ]
    for table in tables:
        _write(out / f"{table.stem}.md", to_markdown(table))
        _write(out / f"{table.stem}.tex", to_latex(table))
        ours = ", ".join(f"{m}: {n}" for m, n in table.counts.items()) or "none"
        files = f"[md]({table.stem}.md), [tex]({table.stem}.tex)"
        lines.append(f"| {table.name} | {table.setting} | {ours} | {files} |")
    if len(failed):
        lines += ["", "Failed runs:", ""]
        lines += [f"- {r.id} ({r.setting}, {r.method}, seed {r.seed}): {_one_line(r.error)}"
                  for r in failed.itertuples()]  # fmt: skip
    _write(out / "README.md", "\n".join(lines) + "\n")
    return out / "README.md"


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
    args = parser.parse_args(argv)
    try:
        paper = read_paper(args.paper)
        benches = {b["method"]: b for b in map(read_bench, args.bench) if b is not None}
        records = load_records(args.runs)
        frame = records_frame(records)
    except ValueError as err:
        print(f"mmar tables: {err}", file=sys.stderr)
        return 2
    if frame.empty:
        print(f"mmar tables: no usable results records in {args.runs} ({len(records)} found); "
              "run `python train.py` or `mmar evaluate` first. Nothing written.")  # fmt: skip
        return 0
    failed = frame[frame["status"] != "ok"]
    summary = (f"From {len(records)} records in {args.runs}: {len(frame) - len(failed)} ok in the "
               f"tables, {len(failed)} failed, {len(records) - len(frame)} skipped (reruns "
               f"replaced, other kinds, ground truth); paper numbers from {args.paper}.")  # fmt: skip
    tables = plan(frame, paper, benches)
    index = write_tables(tables, args.out, summary, failed)
    print(f"mmar tables: {summary}")
    for table in tables:
        ours = ", ".join(f"{m} (n={n})" for m, n in table.counts.items()) or "paper only"
        print(f"  {table.stem:<22} {ours}")
    print(f"written: {len(tables)} tables (.md, .tex) and {index}")
    return 0
