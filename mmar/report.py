"""Printing a run's metrics as a table, in the published units."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mmar.eval.metrics import DEFINITIONS

# The paper's column order, then the extras mmar also reports.
ORDER = ("mpjre", "mpjpe", "mpjve", "hand_pe", "upper_pe", "lower_pe", "root_pe", "jitter",
         "mpjre_body", "root_re", "gt_jitter")  # fmt: skip


def print_record(record: Mapping[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    data = record.get("data", {})
    note = "embedded synthetic motion: not comparable with AMASS" if data.get("synthetic") else ""
    table = Table(
        title=f"{data.get('name', '?')} · {record['meta']['ablation']} · seed {record['seed']}",
        caption=note,
    )
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("unit")
    for name in ORDER:
        table.add_row(name, f"{record['metrics'][name]:.2f}", DEFINITIONS[name].unit)
    console = Console()
    console.print(table)
    stages = ", ".join(
        f"{name} {_provenance(stage)}" for name, stage in record.get("stages", {}).items()
    )
    console.print(f"stages: {stages}; total {record['timings']['total']:.0f} s")
    # never wrapped: a cluster log's path must paste whole
    console.print(f"record: {record['path']}", soft_wrap=True, overflow="ignore", crop=False)


def _provenance(stage: dict) -> str:
    if str(stage.get("key", "")).startswith("official-"):
        return "(imported)"  # weights=official: the release's weights
    return "(cached)" if stage["cached"] else f"{stage['seconds']:.0f} s"
