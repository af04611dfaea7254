"""Damage in the cache is found and repaired, never a raw error.

Each case trains a tiny pipeline, damages one file the way a full disk, a kill or a bad copy does
(truncated, emptied, garbled, removed), and runs the same job again: a warning names the damaged
file and its problem, the file is moved aside (``<name>.damaged``) and the rerun retrains the stage
or prepares the store again, and succeeds. No message advises unpickling (``weights_only=False``).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import pytest
import torch

from mmar.config import compose
from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.pipeline import run
from mmar.stage_cache import DIGEST, SIZE, StageFileError, resume_checkpoint, stage_entry
from tests.conftest import TINY, job_overrides

STAGES = [*TINY, "stages=[tokenizer,generator]"]


def _job(tmp_path: Path, tag: str) -> dict:
    output = f"paths.output_dir={tmp_path / tag}"
    return run(compose("train", [*STAGES, *job_overrides(tmp_path), output]))


@pytest.fixture
def trained(tmp_path) -> dict:
    """A finished tiny job (tokenizer and generator trained, the store prepared)."""
    record = _job(tmp_path, "first")
    assert record["status"] == "ok"
    return record


def _entry(record: dict, stage: str) -> Path:
    return Path(record["stages"][stage]["path"])


def _store(tmp_path: Path) -> Path:
    (store,) = (tmp_path / "cache" / "stores").glob("*/manifest.json")
    return store.parent


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def _rerun(tmp_path: Path, caplog, damaged: Path) -> tuple[dict, str]:
    """The same job again: it succeeds, and one warning names the damaged file."""
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        record = _job(tmp_path, "again")
    assert record["status"] == "ok"
    said = [m for m in _warnings(caplog) if str(damaged) in m]
    assert len(said) == 1, _warnings(caplog)
    assert "weights_only=False" not in caplog.text and "Traceback" not in caplog.text
    return record, said[0]


def _weights(model: Path) -> dict[str, torch.Tensor]:
    return torch.load(model, weights_only=True)["state_dict"]


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _garble(path: Path) -> None:
    """Overwrite bytes in the middle, size unchanged (what a bad copy or a bit-rot does)."""
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = os.urandom(64)
    path.write_bytes(bytes(data))


# --- model.pt ---------------------------------------------------------------------------------


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbled"])
def test_a_damaged_model_file_is_set_aside_and_the_stage_trained_again(
    trained, tmp_path, caplog, damage
):
    entry = _entry(trained, "tokenizer")
    model = entry / "model.pt"
    weights = _weights(model)
    {"empty": lambda p: p.write_bytes(b""), "truncated": _truncate, "garbled": _garble}[damage](
        model
    )
    record, said = _rerun(tmp_path, caplog, model)
    assert {"empty": "empty file", "truncated": "were saved", "garbled": "SHA-256"}[damage] in said
    assert (entry / "model.pt.damaged").is_file() and model.is_file()
    assert not record["stages"]["tokenizer"]["cached"] and record["stages"]["generator"]["cached"]
    # trained again from the same seed: the very same weights, and the same scores
    assert _weights(model).keys() == weights.keys()
    assert all(torch.equal(w, weights[k]) for k, w in _weights(model).items())
    assert record["metrics"] == trained["metrics"]


def test_an_entry_saved_before_digests_is_reused_and_checked_by_reading_it(
    trained, tmp_path, caplog
):
    entry = _entry(trained, "generator")
    info_file = entry / "info.json"
    info = json.loads(info_file.read_text())
    info_file.write_text(json.dumps({k: v for k, v in info.items() if k not in (DIGEST, SIZE)}))
    again = _job(tmp_path, "legacy")
    assert again["stages"]["generator"]["cached"] and again["metrics"] == trained["metrics"]
    _truncate(entry / "model.pt")
    record, said = _rerun(tmp_path, caplog, entry / "model.pt")
    assert "truncated or corrupt" in said and not record["stages"]["generator"]["cached"]
    assert record["metrics"] == trained["metrics"]


def test_loading_a_damaged_model_file_names_it(tmp_path, caplog):
    entry = stage_entry(tmp_path, "refiner", {}, "d", {})
    entry.save(MotionRefiner(RefinerConfig(hidden=8, layers=1)), {"parameters": 1})
    _truncate(entry.model_file)
    with pytest.raises(StageFileError, match=r"model\.pt: .* were saved .*rerun training"):
        entry.load()
    assert (entry.path / "model.pt.damaged").is_file() and not entry.done
    assert str(entry.model_file) in caplog.text


# --- last.ckpt --------------------------------------------------------------------------------


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_a_damaged_last_checkpoint_is_set_aside_and_the_stage_trains_from_the_start(
    trained, tmp_path, caplog, damage
):
    """An interrupted stage (a checkpoint, no model.pt) whose last.ckpt is damaged."""
    entry = _entry(trained, "tokenizer")
    (entry / "model.pt").unlink()
    last = entry / "checkpoints" / "last.ckpt"
    assert last.is_symlink()  # save_last="link": the bytes are the linked file's
    target = last.resolve()
    if damage == "truncated":
        _truncate(target)
    else:
        last.unlink()
        last.write_bytes(os.urandom(5000) if damage == "garbage" else b"")
    damaged = target if damage == "truncated" else last
    record, said = _rerun(tmp_path, caplog, damaged)
    assert "trains from the start" in said
    assert (damaged.parent / (damaged.name + ".damaged")).is_file()
    assert not record["stages"]["tokenizer"]["cached"] and (entry / "model.pt").is_file()
    assert record["metrics"] == trained["metrics"]


def test_an_intact_last_checkpoint_is_resumed(trained):
    """The check reads the checkpoint as Lightning will (weights_only) and keeps a good one."""
    from mmar.stage_cache import StageEntry

    path = _entry(trained, "tokenizer")
    entry = StageEntry("tokenizer", path.name, path)
    assert resume_checkpoint(entry) == path / "checkpoints" / "last.ckpt"
    assert isinstance(torch.load(entry.last_checkpoint, weights_only=True)["state_dict"], dict)


# --- the store ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "damage, says",
    [("truncated", "bytes where"), ("garbled", "SHA-256"), ("removed", "missing")],
)
def test_a_damaged_store_file_is_set_aside_and_the_store_prepared_again(
    trained, tmp_path, caplog, damage, says
):
    store = _store(tmp_path)
    before = json.loads((store / "manifest.json").read_text())
    field = store / "train" / "aa.npy"
    {"truncated": _truncate, "garbled": _garble, "removed": Path.unlink}[damage](field)
    leftover = store / "train" / ".aa.npy.k1ll3d.tmp.npy"  # what a writer killed mid-way leaves
    leftover.write_bytes(b"half")
    record, said = _rerun(tmp_path, caplog, field)
    assert not leftover.exists()
    assert says in said and "prepared again" in said
    after = json.loads((store / "manifest.json").read_text())
    content = lambda files: {n: (f["size"], f["sha256"]) for n, f in files.items()}  # noqa: E731
    assert content(after["files"]) == content(before["files"])  # the same bytes again
    assert (store / "train" / "aa.npy.damaged").is_file() != (damage == "removed")
    # the same data: every stage is reused and scores the same
    assert all(s["cached"] for s in record["stages"].values())
    assert record["metrics"] == trained["metrics"]


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_a_damaged_manifest_is_set_aside_and_the_store_prepared_again(
    trained, tmp_path, caplog, damage
):
    manifest = _store(tmp_path) / "manifest.json"
    text = manifest.read_text()
    manifest.write_text({"garbage": "{not json", "truncated": text[: len(text) // 2], "empty": ""}[damage])  # fmt: skip
    record, said = _rerun(tmp_path, caplog, manifest)
    assert "not a readable manifest" in said
    assert json.loads(manifest.read_text())["counts"] == trained["data"]["counts"]
    assert record["metrics"] == trained["metrics"]


def test_a_store_prepared_before_files_were_listed_is_checked_by_its_structure(
    trained, tmp_path, caplog
):
    store = _store(tmp_path)
    manifest = json.loads((store / "manifest.json").read_text())
    del manifest["files"]
    (store / "manifest.json").write_text(json.dumps(manifest))
    stamp = (store / "manifest.json").stat().st_mtime_ns
    assert _job(tmp_path, "legacy")["status"] == "ok"
    assert (store / "manifest.json").stat().st_mtime_ns == stamp  # reused as it is
    field = store / "test" / "positions.npy"
    _truncate(field, 0.9)
    record, said = _rerun(tmp_path, caplog, field)
    assert "its header says" in said and "files" in json.loads(
        (store / "manifest.json").read_text()
    )
    assert record["metrics"] == trained["metrics"]
