"""Results records: one JSON file per finished run under ``results/runs/`` (docs/contributing.md).

A record is a plain dict with at least ``id``, ``kind`` (``evaluate``, ``train``, ...), ``created``,
``versions`` and ``git_commit``; :func:`new_record` fills those, the caller adds the rest. Records
are written atomically and hold strict JSON: a metric without a value (NaN) is stored as ``null``.

A training run whose test metrics are not all finite did not produce a model: its record has
``status: "failed"``, an ``error`` and ``nonfinite`` naming the metrics and the test sequences with
non-finite values (:func:`nonfinite_values`), and :func:`mmar.pipeline.run` raises :class:`RunFailed`
with it, which ``train.py`` reports as any failure (exit 1; :func:`failure_record` returns the record
already written rather than a second one).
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


# What two runs may differ in and still be seeds of one experiment: the seed, where files go, how
# much is printed and logged.
INCOMPARABLE = ("seed", "paths", "progress", "logger", "hydra", "prepare")


def comparability_key(config: Mapping[str, Any], data_fingerprint: str | None = None) -> str:
    """A hash of the resolved config without what does not change the result (:data:`INCOMPARABLE`,
    ``meta.sweep``, each stage's logging cadence, SAGE's refiner seed), and of the data's bytes:
    records with one key are reruns of one experiment up to the seed."""
    from mmar.stages.config import CADENCE
    from mmar.utils import stable_hash

    sections = {}
    for name, section in config.items():
        if name in INCOMPARABLE:
            continue
        if isinstance(section, Mapping) and isinstance(section.get("fit"), Mapping):
            fit = {k: v for k, v in section["fit"].items() if k not in CADENCE}
            section = {**{k: v for k, v in section.items() if k != "seed"}, "fit": fit}
        sections[name] = section
    if isinstance(sections.get("meta"), Mapping):
        sections["meta"] = {k: v for k, v in sections["meta"].items() if k != "sweep"}
    if isinstance(sections.get("eval"), Mapping):
        sections["eval"] = comparable_eval(sections["eval"])
    return stable_hash({"config": sections, "data": data_fingerprint})


def comparable_eval(section: Mapping[str, Any]) -> dict:
    """``eval:`` as it bears on comparability. Without draws (``samples`` 1, the default) the
    draw settings change nothing, so they are left out: a record keeps the key it had before
    they existed. With draws they make an experiment of their own (docs/multimodality.md)."""
    if (section.get("samples") or 1) > 1:
        return dict(section)
    return {k: v for k, v in section.items() if k not in ("samples", "sampling")}


SHOWN_SEQUENCES = 5  # named in a failed run's error; all are in its ``nonfinite``


class RunFailed(RuntimeError):
    """A run that finished but failed (non-finite test metrics); ``record`` is its written record."""

    def __init__(self, record: Mapping[str, Any]):
        self.record = dict(record)
        super().__init__(record.get("error", "the run failed"))


def _finite(value: Any) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def nonfinite_values(metrics: Mapping[str, Any], per_sequence) -> dict[str, Any] | None:
    """None when every test metric is finite; else the metrics that are not and, per test
    sequence (``per_sequence`` rows: ``name`` and numbers), its columns that are not.

    The run's status follows the metrics alone: a sequence too short for a metric may score NaN
    in its row (no term to average), which the metric's total leaves out."""
    bad_metrics = [name for name, value in metrics.items() if not _finite(value)]
    if not bad_metrics:
        return None
    sequences = {}
    for index, row in enumerate(per_sequence.to_dict("records")):
        columns = [c for c, v in row.items() if c != "name" and not _finite(v)]
        if columns:
            sequences[str(row.get("name", f"#{index}"))] = columns
    return {"metrics": bad_metrics, "sequences": sequences}


def _nonfinite_error(found: Mapping[str, Any]) -> str:
    sequences = found["sequences"]
    named = [
        f"{name} ({', '.join(cols)})" for name, cols in list(sequences.items())[:SHOWN_SEQUENCES]
    ]
    if len(sequences) > SHOWN_SEQUENCES:
        named.append(f"and {len(sequences) - SHOWN_SEQUENCES} more (the record's 'nonfinite')")
    where = (
        f"non-finite values in {len(sequences)} test sequence(s): {'; '.join(named)}"
        if sequences
        else "every sequence's values are finite"
    )
    return f"test metrics not finite ({', '.join(found['metrics'])}); {where}"


def train_record(
    cfg, family, store, fingerprint: str, runs: Mapping, result, timings: dict,
    multimodality: Mapping | None = None,
) -> dict:  # fmt: skip
    """The record of a finished ``python train.py`` job (written, its ``path`` set), with the
    draws of ``eval.samples >= 2`` (:func:`mmar.eval.sampling.multimodality`) if given."""
    from omegaconf import OmegaConf

    from mmar.loggers import run_label
    from mmar.utils import plain

    m = store.manifest
    data = {
        "name": cfg.data.name, "source": cfg.data.get("source"), "protocol": m["protocol"],
        "variant": m["variant"], "counts": m["counts"], "frames": m["frames"], "store": str(store.path),
        "fingerprint": fingerprint, "tracked_joints": m["tracked_joints"],
        "synthetic": cfg.data.get("source") == "synthetic",
        # listed vs kept per split: a split that lost sequences in preparation shows it here
        "listed": m.get("listed", m["counts"]),
        "failed": m.get("failed", {s: m.get("listed", m["counts"])[s] - n for s, n in m["counts"].items()}),
    }  # fmt: skip
    record = new_record(
        "train", run_label(cfg), status="ok", meta=plain(cfg.meta), seed=int(cfg.seed), data=data,
        metrics=result.metrics, per_sequence=result.per_sequence.to_dict("records"),
        stages={n: {"key": r.entry.key, "path": str(r.entry.path), "cached": r.cached,
                    "seconds": r.seconds, "parameters": r.parameters,
                    "resumed": r.resumed} for n, r in runs.items()},
        parameters={"counted": sum(runs[n].parameters for n in family.counted if n in runs),
                    **{n: r.parameters for n, r in runs.items()}},
        timings=timings, eval={"protocol": cfg.eval.protocol, "frames": result.frames,
                               "seconds_per_1000_frames": 1000 * result.seconds / max(result.frames, 1)},
        config=OmegaConf.to_container(cfg, resolve=True),
    )  # fmt: skip
    if multimodality is not None:
        record["multimodality"] = dict(multimodality)
    record["comparable"] = comparability_key(record["config"], fingerprint)
    found = nonfinite_values(result.metrics, result.per_sequence)
    if found is not None:  # no usable model: recorded as failed, saying where the values broke
        record.update(status="failed", error=_nonfinite_error(found), nonfinite=found)
    record["path"] = str(write_record(record, results_dir(cfg) / "runs"))
    return record


def failure_record(cfg, error: BaseException, status: str = "failed") -> dict:
    """The record of a job that failed (or was ``interrupted``): its config and the error, so a
    sweep's gap shows (``mmar tables --failed``). A :class:`RunFailed` error already carries its
    written record: that one is returned, and no second record is written."""
    import traceback

    if isinstance(error, RunFailed) and error.record.get("path"):
        return error.record

    from omegaconf import OmegaConf

    from mmar.loggers import run_label
    from mmar.utils import plain

    record = new_record(
        "train", run_label(cfg), status=status, meta=plain(cfg.meta), seed=int(cfg.seed),
        error=f"{type(error).__name__}: {error}", traceback=traceback.format_exc(),
        metrics={}, config=OmegaConf.to_container(cfg, resolve=False),
    )  # fmt: skip
    record["path"] = str(write_record(record, results_dir(cfg) / "runs"))
    return record


def results_dir(cfg) -> Path:
    """``paths.results_dir``, else ``<repo>/results``."""
    return Path(cfg.paths.results_dir).expanduser() if cfg.paths.get("results_dir") else RESULTS_DIR
