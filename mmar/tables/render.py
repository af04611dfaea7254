"""The tables written out: markdown and LaTeX per table, and the index ``README.md``."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd

from mmar.tables.build import Table, one_line
from mmar.tables.specs import COLUMNS
from mmar.utils import atomic_write, inside


def _header(table: Table) -> list[str]:
    return ["Method", "", *(table.labels or [COLUMNS[c][1] for c in table.columns])]


def to_markdown(table: Table) -> str:
    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    rule = "|" + "|".join([":--", ":--", *["--:"] * len(table.columns)]) + "|"
    body = [line(_header(table)), rule, *map(line, table.rows)]
    return "\n".join([f"# {table.title}", "", *body, "", *(f"- {n}" for n in table.notes)]) + "\n"


_TEX = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
        "~": r"\textasciitilde{}", "\\": r"\textbackslash{}", "±": r"$\pm$", "Δ": r"$\Delta$",
        "−": "$-$", "–": "--", "—": "---", "÷": r"$\div$", "…": r"\ldots{}", "τ": r"$\tau$",
        "→": r"$\rightarrow$"}  # fmt: skip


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


MD_TEX = (".md", ".tex")


def write_tables(tables: list[Table], out: Path, summary: str, failed: pd.DataFrame) -> Path:
    """Every table as ``<table>_<setting>.md`` and ``.tex``, and the index ``README.md``, all in
    ``out`` (:attr:`Table.stem` is a safe file name; :func:`mmar.utils.inside` checks the rest)."""
    lines = [
        "# Tables",
        "",
        summary,
        "",
        "| table | setting | ours (seeds) | files |",
        "|---|---|---|---|",
    ]
    names = {f"{t.stem}{x}": f"table {t.name!r} of {t.setting!r}" for t in tables for x in MD_TEX}
    names["README.md"] = "the tables' index"
    paths = {name: inside(out, name, what) for name, what in names.items()}  # before any write
    for table in tables:
        _write(paths[f"{table.stem}.md"], to_markdown(table))
        _write(paths[f"{table.stem}.tex"], to_latex(table))
        ours = ", ".join(f"{m}: {n}" for m, n in table.counts.items()) or "none"
        files = f"[md]({table.stem}.md), [tex]({table.stem}.tex)"
        lines.append(f"| {table.name} | {table.setting} | {ours} | {files} |")
    if len(failed):
        lines += ["", "Failed runs:", ""]
        lines += [f"- {r.id} ({r.setting}, {r.method}, seed {r.seed}): {one_line(r.error)}"
                  for r in failed.itertuples()]  # fmt: skip
    _write(paths["README.md"], "\n".join(lines) + "\n")
    return paths["README.md"]
