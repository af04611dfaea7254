"""The tables as rows of text: the paper's rows, ours under them (mean ± std), Δ and notes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pandas as pd

from mmar.data.protocols import PAPER_SETTINGS
from mmar.tables.specs import COLUMNS, MAIN, REPRODUCES, SETTING_LABELS, SPECS, VARIANTS, Spec
from mmar.utils import safe_stem


@dataclass
class Table:
    name: str
    setting: str
    title: str
    columns: list[str]  # CSV column names; the header adds "Method" and the row kind
    rows: list[list[str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # ours: method -> seeds
    scope: str = ""  # a file-name suffix for an experiment other than the setting's main one
    labels: list[str] | None = None  # column headers; None: the paper columns' (specs.COLUMNS)

    @property
    def stem(self) -> str:
        """The file name (without suffix): ``<table>_<setting><scope>`` made safe (:func:`safe_stem`),
        since the setting and scope come from the records' content."""
        return safe_stem(f"{self.name}_{self.setting}{self.scope}")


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
    table.notes.insert(0, _shown(here))
    return table


def _shown(here: pd.DataFrame) -> str:
    """What the table's rows of ours are: the experiment(s) and protocol(s) they ran."""
    trained = here[here["experiment"] != ""]
    experiments = ", ".join(sorted(set(trained["experiment"]))) or "none (baselines only)"
    protocols = ", ".join(sorted(set(here["protocol"]))) or "–"
    return f"Ours: experiment {experiments}; protocol {protocols}."


def one_line(text: str, limit: int = 160) -> str:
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
    """Every table the finished records call for: per setting and experiment the main comparison,
    then each paper table with a record of a method of its own. Records of different experiments
    or protocols never share a table (:func:`scopes`); failed runs are in none. Records with
    draws (``eval.samples >= 2``) are in their setting's multimodality table alone."""
    from mmar.tables.multimodality import build_multimodality

    order = {s: i for i, s in enumerate(PAPER_SETTINGS.values())}
    ok = frame[frame["status"] == "ok"]
    drawn, ok = ok[ok["samples"] > 1], ok[ok["samples"] <= 1]  # draws: their own table only
    settings = sorted(set(ok["setting"]) | set(drawn["setting"]),
                      key=lambda s: (order.get(s, len(order)), s))  # fmt: skip
    tables = []
    for setting in settings:
        for suffix, here in _scopes(ok[ok["setting"] == setting]):
            methods = set(here["method"])
            specs = [MAIN, *(s for s in SPECS if set(s.wanted) & methods)]
            tables += [
                _scoped(build_table(s, setting, here, paper, benches), suffix) for s in specs
            ]
        for suffix, here in _scopes(drawn[drawn["setting"] == setting]):
            tables.append(_scoped(build_multimodality(setting, here), suffix))
    return tables


def _scopes(part: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    return scopes(part) if len(part) else []


def _scoped(table: Table, suffix: str) -> Table:
    table.scope = suffix
    if suffix:
        table.title += f" ({suffix[1:]})"
    return table


def scopes(here: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """One setting's records split by experiment and protocol, the most common first (its tables
    keep the plain names; the others' are suffixed ``_<experiment>[-<protocol>]``). Baselines,
    which have no experiment, join every scope. Within a scope a method whose records differ in
    config (the comparability key) keeps its label for the most common config; the others are
    rows of their own, labelled with their key."""
    trained = here[here["experiment"] != ""]
    if trained.empty:
        return [("", here)]
    sizes = trained.groupby(["experiment", "protocol"], sort=False).size()
    ranked = sorted(sizes.index, key=lambda k: -sizes[k])  # stable: first seen wins a tie
    out = []
    for rank, (experiment, protocol) in enumerate(ranked):
        mine = (here["experiment"] == experiment) & (here["protocol"] == protocol)
        part = _by_config(here[mine | (here["experiment"] == "")])  # in the records' order
        suffix = (
            "" if rank == 0 else f"_{experiment}" + ("" if protocol == "online" else f"-{protocol}")
        )
        out.append((suffix, part))
    return out


def _by_config(part: pd.DataFrame) -> pd.DataFrame:
    part = part.copy()
    for method, rows in part[part["experiment"] != ""].groupby("method", sort=False):
        keys = rows["key"].value_counts()
        for key in keys.index[1:]:
            part.loc[(part["method"] == method) & (part["key"] == key), "method"] = (
                f"{method} [config {key[:6]}]"
            )
    return part
