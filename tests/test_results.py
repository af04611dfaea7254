"""Results records: unique ids, strict JSON, atomic writes, loading."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mmar.results import load_records, new_record, write_record


def test_records_round_trip_as_strict_json(tmp_path):
    record = new_record(
        "evaluate",
        label="mean pose/toy",
        metrics={"mpjpe": np.float32(2.5), "jitter": float("nan")},
    )
    path = write_record(record, tmp_path)
    assert (
        path.name == f"{record['id']}.json" and "/" not in record["id"] and " " not in record["id"]
    )
    text = path.read_text()
    assert "NaN" not in text
    (loaded,) = load_records(tmp_path)
    assert loaded["metrics"] == {"mpjpe": 2.5, "jitter": None}
    assert loaded["kind"] == "evaluate" and set(loaded["versions"]) == {"python", "torch", "mmar"}
    assert loaded["git_commit"] is None or len(loaded["git_commit"]) == 40
    assert json.loads(text)["created"] == record["created"]


def test_ids_are_unique_and_kinds_filter(tmp_path):
    ids = {write_record(new_record(kind), tmp_path).stem for kind in ("evaluate", "train", "train")}
    assert len(ids) == 3
    assert [r["kind"] for r in load_records(tmp_path, kind="train")] == ["train", "train"]
    assert load_records(tmp_path / "missing") == []


def test_loading_skips_writes_in_progress_and_names_bad_files(tmp_path):
    write_record(new_record("evaluate"), tmp_path)
    (tmp_path / ".x.json.tmp.json").write_text("{")
    assert len(load_records(tmp_path)) == 1
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match=r"broken\.json: not a readable results record"):
        load_records(tmp_path)
    (tmp_path / "broken.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"broken\.json: not a results record"):
        load_records(tmp_path)
    with pytest.raises(ValueError, match="needs 'id'"):
        write_record({"kind": "evaluate"}, tmp_path)


def test_draw_settings_are_in_the_comparability_key_only_with_draws():
    from mmar.results import comparability_key

    before = {"seed": 0, "eval": {"protocol": "online", "decoding": {"mode": "soft"}}}
    sampling = {"taus": [1.0], "top_k": 0, "top_p": 1.0}
    default = {**before, "eval": {**before["eval"], "samples": 1, "sampling": sampling}}
    assert comparability_key(default, "data") == comparability_key(before, "data")
    other_taus = {**default, "eval": {**default["eval"], "sampling": {**sampling, "taus": [2.0]}}}
    assert comparability_key(other_taus, "data") == comparability_key(before, "data")  # unused
    drawn = {**default, "eval": {**default["eval"], "samples": 4}}
    hotter = {**drawn, "eval": {**drawn["eval"], "sampling": {**sampling, "taus": [2.0]}}}
    keys = {comparability_key(c, "data") for c in (before, drawn, hotter)}
    assert len(keys) == 3
