"""Results records: one JSON file per finished run under ``results/runs/`` (DESIGN.md §9).

A record is a plain dict with at least ``id``, ``kind`` (``evaluate``, ``train``, ...), ``created``,
``versions`` and ``git_commit``; :func:`new_record` fills those, the caller adds the rest. Records
are written atomically and hold strict JSON: a metric without a value (NaN) is stored as ``null``.
"""

from __future__ import annotations

import json
import math
import platform
import re
import subprocess
import uuid
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from mmar.paths import REPO_ROOT, RESULTS_DIR
from mmar.utils import write_json

RUNS_DIR = RESULTS_DIR / "runs"


def versions() -> dict[str, str]:
    import torch

    import mmar

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mmar": mmar.__version__,
    }


def git_commit() -> str | None:
    """The checkout's commit, or None outside a git checkout (an installed package, no git)."""
    try:
        done = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=10, check=False,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    if done.returncode != 0:
        return None
    return done.stdout.strip() or None


def new_record(kind: str, label: str = "", **fields: Any) -> dict[str, Any]:
    """A record of ``kind`` with a unique, time-sortable id (``label`` makes it readable)."""
    created = datetime.now(timezone.utc)
    words = [created.strftime("%Y%m%d-%H%M%S"), kind, label, uuid.uuid4().hex[:8]]
    run_id = re.sub(r"[^A-Za-z0-9_.-]+", "-", "-".join(w for w in words if w))
    return {
        "id": run_id, "kind": kind, "created": created.isoformat(timespec="seconds"),
        "versions": versions(), "git_commit": git_commit(), **fields,
    }  # fmt: skip


def _strict_json(value: Any) -> Any:
    """NaN/inf -> None, numpy scalars -> Python numbers, paths -> str, recursively."""
    if isinstance(value, Mapping):
        return {str(k): _strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict_json(v) for v in value]
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def write_record(record: Mapping[str, Any], out_dir: str | Path = RUNS_DIR) -> Path:
    """Write ``<out_dir>/<id>.json`` atomically; returns its path."""
    for key in ("id", "kind"):
        if not record.get(key):
            raise ValueError(f"a results record needs {key!r}; make it with new_record()")
    path = Path(out_dir) / f"{record['id']}.json"
    write_json(path, _strict_json(record))
    return path


def load_records(directory: str | Path = RUNS_DIR, kind: str | None = None) -> list[dict]:
    """Every record in ``directory`` (none if it does not exist), oldest id first."""
    records = []
    for path in sorted(Path(directory).glob("*.json")):
        if path.name.startswith("."):  # an atomic write in progress
            continue
        try:
            record = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"{path}: not a readable results record ({err})") from err
        if not isinstance(record, dict) or "kind" not in record or "id" not in record:
            raise ValueError(f"{path}: not a results record (a JSON object with 'id' and 'kind')")
        if kind is None or record["kind"] == kind:
            records.append(record)
    return records
