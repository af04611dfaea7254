"""What ``mmar tables`` reads: results records as one row each, the paper's CSV, bench JSON."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import pandas as pd

from mmar.tables.build import one_line
from mmar.tables.specs import BASELINES, COLUMNS, NOT_METHODS, model_label, setting_of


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
    config = record.get("config") or {}
    data = record.get("data") or config.get("data") or {}
    seed = record.get("seed")
    row = {
        "id": record["id"], "status": record.get("status", "ok"), "setting": setting_of(data),
        "method": method, "seed": "none" if seed is None else str(seed),
        "error": record.get("error", ""), **_experiment(record, config, data),
    }  # fmt: skip
    texts = ("id", "status", "setting", "method", "seed", "experiment", "protocol", "key")
    odd = [column for column in texts if not isinstance(row[column], str)]
    if odd:
        raise ValueError(f"{odd[0]} is {row[odd[0]]!r}, not a text")
    tracked = data.get("tracked_joints")  # a failed run's unresolved config may hold a string
    row["trackers"] = len(tracked) if isinstance(tracked, list) else 0
    row["samples"], row["draws"] = 1, None
    if row["status"] != "ok":
        return row
    block = record.get("multimodality")
    if block is not None:  # eval.samples >= 2: the multimodality table's, and only its
        if not isinstance(block, Mapping) or not isinstance(block.get("draws"), list):
            raise ValueError("its multimodality block has no list of draws")
        row["samples"], row["draws"] = int(block["samples"]), block["draws"]
    metrics = record.get("metrics")
    if not isinstance(metrics, Mapping) or not metrics:
        raise ValueError(f"{record.get('path') or record['id']}: status 'ok' but no metrics")
    for column, (key, _) in COLUMNS.items():
        value = metrics.get(key) if key else None
        row[column] = math.nan if value is None else float(value) / (100 if key == "jitter" else 1)
    counted = (record.get("parameters") or {}).get("counted")
    row["Params_M"] = counted / 1e6 if counted else math.nan
    return row


def _experiment(record: Mapping, config: Mapping, data: Mapping) -> dict[str, str]:
    """What makes records comparable: the experiment (sizes), the protocol and the
    comparability key (:func:`mmar.results.comparability_key`; ``""`` where a record has no
    config, e.g. a baseline's, which is the same at any experiment)."""
    from mmar.results import comparability_key, comparable_eval
    from mmar.utils import stable_hash

    eval_config = config.get("eval") if isinstance(config.get("eval"), Mapping) else {}
    protocol = record.get("protocol") or eval_config.get("protocol") or "online"
    key = record.get("comparable")
    if key is None and record["kind"] == "train" and config:
        key = comparability_key(config, data.get("fingerprint"))
    if record["kind"] == "evaluate":  # a baseline or a trained model scored by mmar evaluate
        fields = {k: record.get(k) for k in ("predictor", "protocol", "gt_rotations", "split")}
        given = record.get("eval")  # without draws, hashed as before eval.samples existed
        fields |= {"meta": record.get("meta"),
                   "eval": comparable_eval(given) if isinstance(given, Mapping) else given}  # fmt: skip
        trained = record.get("predictor") == "trained"
        key = stable_hash(fields) if trained else ""
    experiment = (record.get("meta") or {}).get("experiment")
    if not experiment:  # a baseline is the same at any experiment ("": it joins them all)
        experiment = "" if record["kind"] == "evaluate" and not key else "unnamed"
    return {"experiment": experiment, "protocol": protocol, "key": key or ""}


def read_records(directory: str | Path) -> tuple[list[dict], list[str]]:
    """The results records in ``directory`` (oldest id first; none if it does not exist) that
    :func:`describe` can read, and one warning per file it cannot (not JSON, not a record, a field
    missing or of the wrong type), naming the file: one bad file never blocks the tables."""
    records, skipped = [], []
    for path in sorted(Path(directory).glob("*.json")):
        if path.name.startswith("."):  # an atomic write in progress
            continue
        try:
            record = json.loads(path.read_text())
            if not isinstance(record, dict) or "kind" not in record or "id" not in record:
                raise ValueError("not a JSON object with 'id' and 'kind'")
            describe(record)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:  # bad JSON too
            why = err if isinstance(err, ValueError) else f"{type(err).__name__}: {err}"
            skipped.append(f"{path}: skipped, not a usable results record ({one_line(why, 200)})")
            continue
        records.append(record)
    return records, skipped


def records_frame(records: list[Mapping]) -> pd.DataFrame:
    """Every usable record; an ok rerun of a (setting, method, seed) of one experiment replaces
    the older one."""
    columns = ["id", "status", "setting", "method", "seed", "error", "trackers",
               "experiment", "protocol", "key", "samples", "draws", *COLUMNS]  # fmt: skip
    frame = pd.DataFrame([r for r in map(describe, records) if r is not None], columns=columns)
    ok = frame[frame["status"] == "ok"]
    latest = ~ok.duplicated(["setting", "method", "seed", "key"], keep="last")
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
