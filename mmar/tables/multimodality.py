"""The multimodality table (not in the paper; docs/multimodality.md): for each method and way of
drawing, the errors of N reconstructions per sequence (mean and best-of-N), how far apart they are
(APD) and how often their tokens differ, from the records' ``multimodality`` blocks."""

from __future__ import annotations

import math
from collections.abc import Mapping

import pandas as pd

from mmar.tables.build import Table, _fmt, _shown
from mmar.tables.specs import (
    MULTIMODAL_COLUMNS,
    MULTIMODALITY,
    SETTING_LABELS,
    TOKENS_LABEL,
    draw_label,
)

TOKENS = "Tokens"


def _value(entry: Mapping, path: tuple[str, ...]) -> float:
    for key in path:
        entry = entry.get(key) if isinstance(entry, Mapping) else None
    return math.nan if entry is None else float(entry)


def draw_rows(here: pd.DataFrame) -> pd.DataFrame:
    """One row per draw entry of each record: method, how it drew, N, and the table's values."""
    rows = []
    for record in here.itertuples():
        for entry in record.draws:
            row = {"method": record.method, "label": draw_label(entry.get("settings") or {}),
                   "samples": record.samples, "id": record.id}  # fmt: skip
            for column, (path, _) in MULTIMODAL_COLUMNS.items():
                value = record.MPJPE if path[0] == "published" else _value(entry, path)
                row[column] = value / 100 if column.startswith("Jitter") else value
            tokens = entry.get("tokens") or {}
            row[TOKENS] = tuple(tokens.get("differ") or ())
            rows.append(row)
    return pd.DataFrame(
        rows, columns=["method", "label", "samples", "id", *MULTIMODAL_COLUMNS, TOKENS]
    )


def _tokens(shares: pd.Series) -> str:
    """Per scale the mean share over seeds, in %; "–" for a model without tokens."""
    if not len(shares) or not len(shares.iloc[0]):
        return "–"
    per_scale = zip(*shares, strict=True)
    return " / ".join(f"{100 * sum(s) / len(s):.1f}" for s in per_scale)


def build_multimodality(setting: str, here: pd.DataFrame) -> Table:
    """The table of one setting's records with draws: one row per (method, way of drawing, N)."""
    rows = draw_rows(here)
    rank = {m: i for i, m in enumerate(MULTIMODALITY.methods)}
    keys = ["method", "label", "samples"]
    groups = rows.groupby(keys, sort=False)
    order = sorted(groups.groups, key=lambda k: rank.get(k[0], len(rank)))  # stable: seen order
    columns = list(MULTIMODAL_COLUMNS)
    title = f"{MULTIMODALITY.title} — {SETTING_LABELS.get(setting, f'data {setting!r}')}"
    counts = rows.groupby("method", sort=False)["id"].nunique()
    table = Table(
        MULTIMODALITY.name, setting, title, [*columns, TOKENS],
        labels=[*(label for _, label in MULTIMODAL_COLUMNS.values()), TOKENS_LABEL],
        counts={m: int(n) for m, n in counts.items()},
    )  # fmt: skip
    for key in order:
        group = groups.get_group(key)
        method, label, samples = key
        cells = [_fmt(group[c].mean(), group[c].std()) for c in columns]
        kind = f"{label}, N={samples}, n={len(group)}"
        table.rows.append([method, kind, *cells, _tokens(group[TOKENS])])
    table.notes = [_shown(here), *NOTES]
    return table


NOTES = (
    "Not in the paper (no published numbers): N reconstructions of every test sequence "
    "(eval.samples = N). MotionMAR draws with sample decoding at temperature τ; SAGE from fresh "
    "diffusion noise per sample; the continuous AE's MAN regresses its latents, so it has "
    "nothing to sample and its draws are one reconstruction N times.",
    "MPJPE, test decoding: the record's published value (the configured eval.decoding, e.g. "
    "soft τ 2.75), which the other tables show.",
    "mean: the mean over the N samples of a sequence's error; best-of-N: the lowest of them, "
    "chosen per sequence and per metric; both then averaged over sequences.",
    "APD: the mean distance (cm) between the joints of two samples, over frames and sample pairs: "
    "all 22 joints, the lower body (pelvis, hips, knees, ankles, feet), the hands (wrists), the "
    "root (pelvis). Bodies are placed at the observed head, so 0 means every sample is the same.",
    "Tokens differing: per scale, coarse to fine, the share of the token positions of the online "
    "windows where not all N samples chose the same code; – : no tokens (continuous latents, "
    "diffusion).",
    "Ours: mean ± sample std over n seeds (one seed: its value); jitter ÷ 100 = 10^2 m/s^3.",
)
