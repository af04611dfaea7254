import json

import numpy as np
import pytest

import mmar.data.prepare as prep
from mmar.body import Skeleton
from mmar.data.amass import load_sequence
from mmar.data.features import compute_features
from mmar.data.prepare import prepare
from tests.data.helpers import write_motion

NAMES = {"train": [f"A/s{i}/take{i}_poses.npz" for i in range(5)], "test": ["A/t/take_poses.npz"]}


@pytest.fixture
def folder(tmp_path):
    root = tmp_path / "raw"
    for split, names in NAMES.items():
        for i, name in enumerate(names):  # distinct content: the same bytes in two splits leak
            write_motion(root / name, frames=40 + 7 * i, seed=i + 100 * (split == "test"))
    (root / "splits").mkdir()
    for split, names in NAMES.items():
        (root / "splits" / f"{split}.txt").write_text("\n".join(names) + "\n")
    return {"name": "toy", "source": "folder", "root": str(root), "tracked_joints": [15, 20, 21]}


def test_store_holds_the_features(folder, tmp_path):
    store = prepare(folder, tmp_path / "cache", workers=1, progress=False)
    assert store.manifest["counts"] == {"train": 5, "test": 1}
    train = store.split("train")
    assert train.names == NAMES["train"]
    seq = load_sequence(tmp_path / "raw" / NAMES["train"][3]).at_60fps()
    expected = compute_features(seq.poses, seq.trans, Skeleton.smplh_male(), (15, 20, 21))
    got = train.features(3)
    for key, value in expected.arrays().items():
        np.testing.assert_array_equal(getattr(got, key), value)
    assert isinstance(train.fields["targets"], np.memmap)
    assert store.manifest["sources"][NAMES["train"][3]]["stride"] == 2
    assert not (store.path / "parts").exists()


def test_failures_are_reported_and_do_not_stop_the_run(folder, tmp_path):
    root = tmp_path / "raw"
    bad = root / NAMES["train"][1]
    bad.write_bytes(bad.read_bytes()[:500])
    (root / "splits" / "train.txt").write_text(
        "\n".join([*NAMES["train"], "A/x/missing_poses.npz"])
    )
    store = prepare(folder, tmp_path / "cache", workers=1, progress=False)
    assert store.manifest["counts"]["train"] == 4
    report = json.loads((store.path / "report.json").read_text())
    problems = {f["name"]: f["error"] for f in report["failures"]}
    assert "truncated or corrupt" in problems[NAMES["train"][1]]
    assert "not found" in problems["A/x/missing_poses.npz"]


def test_rerun_is_a_no_op_and_changes_are_picked_up(folder, tmp_path, monkeypatch):
    first = prepare(folder, tmp_path / "cache", workers=1, progress=False)
    stamp = (first.path / "manifest.json").stat().st_mtime_ns

    def must_not_run(*args, **kwargs):
        raise AssertionError("an unchanged store was prepared again")

    monkeypatch.setattr(prep, "process", must_not_run)
    again = prepare(folder, tmp_path / "cache", workers=1, progress=False)
    assert again.path == first.path and (again.path / "manifest.json").stat().st_mtime_ns == stamp
    monkeypatch.undo()
    write_motion(tmp_path / "raw" / NAMES["test"][0], frames=90, seed=9)
    changed = prepare(folder, tmp_path / "cache", workers=1, progress=False)
    assert changed.manifest["frames"]["test"] == 44  # 90 frames at 120 Hz -> 45 at 60 fps -> 44


def test_interrupted_run_resumes(folder, tmp_path, monkeypatch):
    calls = []
    real = prep.process

    def interrupted(task, *args):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(task.name)
        return real(task, *args)

    monkeypatch.setattr(prep, "process", interrupted)
    with pytest.raises(KeyboardInterrupt):
        prepare(folder, tmp_path / "cache", workers=1, progress=False)
    resumed = []
    monkeypatch.setattr(
        prep, "process", lambda task, *a: resumed.append(task.name) or real(task, *a)
    )
    store = prepare(folder, tmp_path / "cache", workers=1, progress=False)
    assert sorted(resumed) == sorted(set(NAMES["train"] + NAMES["test"]) - set(calls))
    assert store.manifest["counts"] == {"train": 5, "test": 1}


def test_parallel_workers_give_the_same_store(folder, tmp_path):
    one = prepare(folder, tmp_path / "c1", workers=1, progress=False)
    two = prepare(folder, tmp_path / "c2", workers=2, progress=False)
    for split in ("train", "test"):
        for key, arr in one.split(split).fields.items():
            np.testing.assert_array_equal(arr, two.split(split).fields[key])


def test_amass_source_with_split_lists(tmp_path):
    root = tmp_path / "AMASS"
    write_motion(root / "CMU/01/01_01_poses.npz")
    write_motion(root / "CMU/02/02_01_poses.npz", seed=1)
    (tmp_path / "splits" / "S3").mkdir(parents=True)
    (tmp_path / "splits" / "S3" / "train.txt").write_text("CMU/01/01_01_poses.npz\n")
    (tmp_path / "splits" / "S3" / "test.txt").write_text("CMU/02/02_01_poses.npz\n")
    data = {"name": "s3", "source": "amass", "protocol": "S3", "amass_root": str(root),
            "split_dir": str(tmp_path / "splits"), "tracked_joints": [15, 20, 21]}  # fmt: skip
    with pytest.warns(UserWarning, match="published protocol"):
        store = prepare(data, tmp_path / "cache", workers=1, progress=False)
    assert store.manifest["variant"] == {"train": "custom (1)", "test": "custom (1)"}
    assert store.manifest["protocol"] == "S3"


def test_a_split_with_none_of_its_files_names_the_root_and_leaves_no_store(folder, tmp_path):
    from mmar.data.store import StoreError

    for name in NAMES["train"]:
        (tmp_path / "raw" / name).unlink()
    with pytest.raises(
        StoreError, match=r"raw: none of the 5 files the train split lists is there"
    ):
        prepare(folder, tmp_path / "cache", workers=1, progress=False)
    assert not list((tmp_path / "cache").rglob("manifest.json"))
    assert not [p for p in (tmp_path / "cache").rglob("*") if p.suffix == ".npz"]


def test_many_failures_are_counted_not_listed(folder, tmp_path, caplog):
    missing = [f"A/m/missing{i}_poses.npz" for i in range(12)]
    (tmp_path / "raw" / "splits" / "train.txt").write_text("\n".join([*NAMES["train"], *missing]))
    with caplog.at_level("WARNING", logger="mmar.data.prepare"):
        store = prepare(folder, tmp_path / "cache", workers=1, progress=False)
    lines = [r.getMessage() for r in caplog.records if r.name == "mmar.data.prepare"]
    skipped = [line for line in lines if "skipped" in line]
    assert len(skipped) == prep.SHOWN + 1 and "and 7 more skipped" in skipped[-1]
    assert "train split: kept 5 of its 17 listed sequences, 12 failed" in lines[-1]
    assert len(json.loads((store.path / "report.json").read_text())["failures"]) == 12
