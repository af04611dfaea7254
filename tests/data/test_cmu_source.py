"""The ``cmu`` data source: the shared CMU clips imported once, split by clip and prepared
(skipped when ../shared/mocap is absent)."""

from __future__ import annotations

import json
import logging
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.config import compose
from mmar.data import bvh
from mmar.data.amass import load_sequence
from mmar.data.datamodule import MotionDataModule
from mmar.data.prepare import prepare
from mmar.data.protocols import ProtocolError
from mmar.data.sources import resolve_source
from mmar.utils import plain

TRAIN = ["09_01", "111_10", "111_37", "75_10", "93_03"]
TEST = ["115_06", "16_27"]


def _entries(clips):
    return [f"CMU_bvh/{clip}_poses.npz" for clip in clips]


@pytest.fixture(scope="module")
def data(cmu_dir):
    """``data=cmu`` as ``train.py`` composes it, on the shared clips."""
    return plain(compose("train", ["data=cmu", f"data.bvh_dir={cmu_dir}"]).data)


@pytest.fixture(scope="module")
def stores(data, tmp_path_factory):
    """The config prepared into two separate caches."""
    caches = [tmp_path_factory.mktemp(f"cache{i}") for i in range(2)]
    return caches, [prepare(data, cache, workers=1, progress=False) for cache in caches]


def test_the_split_by_clip(data, stores):
    store = stores[1][0]
    assert store.manifest["protocol"] == "cmu"
    assert store.manifest["counts"] == {"train": 5, "test": 2}
    assert store.split("train").names == _entries(TRAIN)
    assert store.split("test").names == _entries(TEST)
    assert store.tracked_joints == (15, 20, 21)
    root = resolve_source(data, stores[0][0]).root
    assert (root / "splits" / "test.txt").read_text().split() == _entries(TEST)
    # The config's validation: one training clip held out, never a test clip.
    module = MotionDataModule(store, val_fraction=data["val_fraction"], val_on_test=False)
    train = store.split("train").names
    assert [train[i] for i in module.val_sequences] == _entries(["75_10"])
    assert len(module.train_sequences) == 4


def test_two_caches_give_the_same_store(data, stores):
    (one, two), (first, second) = stores
    roots = [resolve_source(data, cache).root for cache in (one, two)]
    assert roots[0].relative_to(one) == roots[1].relative_to(two)
    for split in ("train", "test"):
        assert len({(root / "splits" / f"{split}.txt").read_text() for root in roots}) == 1
        assert first.split(split).names == second.split(split).names
        for key, values in first.split(split).fields.items():
            np.testing.assert_array_equal(values, second.split(split).fields[key])


def test_frame_counts_follow_the_bvh(cmu_dir, data, stores):
    """BVH frames - the T-pose at 120 Hz, every second frame at 60 fps, one less for velocities."""
    store, root = stores[1][0], resolve_source(data, stores[0][0]).root
    frames = {clip: len(bvh.read_bvh(cmu_dir / f"{clip}.bvh").motion) for clip in TRAIN + TEST}
    assert frames["16_27"] == 244
    for split, names in (("train", TRAIN), ("test", TEST)):
        lengths = dict(zip(store.split(split).names, store.split(split).lengths, strict=True))
        for clip in names:
            imported = load_sequence(root / f"CMU_bvh/{clip}_poses.npz")
            assert imported.source_fps == 120.0 and len(imported.poses) == frames[clip] - 1
            assert lengths[f"CMU_bvh/{clip}_poses.npz"] == math.ceil((frames[clip] - 1) / 2) - 1
            assert store.manifest["sources"][f"CMU_bvh/{clip}_poses.npz"]["stride"] == 2
    assert store.manifest["frames"]["test"] == 178 + 121


def test_every_clip_stands_on_the_floor(data, stores, skeleton):
    root = resolve_source(data, stores[0][0]).root
    for clip in TRAIN + TEST:
        sequence = load_sequence(root / f"CMU_bvh/{clip}_poses.npz")
        local = axis_angle_to_rotmat(torch.from_numpy(sequence.poses))
        _, joints = skeleton.forward_kinematics(local, torch.from_numpy(sequence.trans))
        assert abs(float(joints[:, bvh.FEET, 2].min())) < 1e-9, clip


def _no_import(*args, **kwargs):
    raise AssertionError("a clip was imported (or parsed) again")


def test_rerun_imports_and_prepares_nothing(data, stores, monkeypatch):
    cache, store = stores[0][0], stores[1][0]
    stamp = (store.path / "manifest.json").stat().st_mtime_ns
    monkeypatch.setattr(bvh, "import_bvh", _no_import)
    monkeypatch.setattr(bvh, "read_bvh", _no_import)
    again = prepare(data, cache, workers=1, progress=False)
    assert again.path == store.path
    assert (again.path / "manifest.json").stat().st_mtime_ns == stamp


@pytest.fixture(scope="module")
def broken(cmu_dir, tmp_path_factory):
    """Three clips (one in a subfolder) and a truncated one."""
    folder = tmp_path_factory.mktemp("bvh")
    (folder / "sub").mkdir()
    for clip in ("09_01", "16_27"):
        shutil.copy(cmu_dir / f"{clip}.bvh", folder / f"{clip}.bvh")
    shutil.copy(cmu_dir / "111_37.bvh", folder / "sub" / "111_37.bvh")
    lines = (cmu_dir / "75_10.bvh").read_bytes().splitlines(keepends=True)
    (folder / "broken.bvh").write_bytes(b"".join(lines[:-10]))
    return {"name": "cmu", "source": "cmu", "bvh_dir": str(folder), "tracked_joints": [15, 20, 21]}


def test_a_broken_clip_is_reported_and_skipped(broken, tmp_path, caplog, monkeypatch):
    path = f"{broken['bvh_dir']}/broken.bvh"
    problem = "266 motion lines, but 'Frames: 276': truncated"
    with caplog.at_level(logging.WARNING, logger="mmar.data.sources"):
        store = prepare(broken, tmp_path, workers=1, progress=False)
    assert f"skipped {path}: line " in caplog.text and problem in caplog.text
    assert store.split("train").names == _entries(["09_01", "111_37"])
    assert store.split("test").names == _entries(["16_27"])  # the lowest hash, as among all seven
    record = json.loads((Path(store.manifest["root"]) / "import.json").read_text())
    assert list(record["failures"]) == ["broken.bvh"]
    assert problem in record["failures"]["broken.bvh"]
    assert record["clips"]["111_37"] == "sub/111_37.bvh"
    # The failure is remembered (not parsed again) and reported again.
    caplog.clear()
    monkeypatch.setattr(bvh, "read_bvh", _no_import)
    monkeypatch.setattr(bvh, "import_bvh", _no_import)
    with caplog.at_level(logging.WARNING, logger="mmar.data.sources"):
        assert prepare(broken, tmp_path, workers=1, progress=False).path == store.path
    assert f"skipped {path}: line " in caplog.text


def test_explicit_test_clips(broken, tmp_path):
    source = resolve_source({**broken, "test_clips": ["09_01", "111_37"]}, tmp_path)
    assert source.lists.splits == {
        "train": _entries(["16_27"]),
        "test": _entries(["09_01", "111_37"]),
    }
    assert (source.root / "splits" / "train.txt").read_text() == "CMU_bvh/16_27_poses.npz\n"


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"test_clips": ["16_27", "broken"]}, "['broken'] not among the imported clips"),
        ({"test_clips": [1627]}, "1627 is not a clip name; YAML and Hydra read 16_27"),
        ({"test_clips": ["09_01", "16_27", "111_37"]}, "at least one clip on each side"),
        ({"test_fraction": 1.0}, "test_fraction=1.0: must be between 0 and 1"),
        ({"bvh_dir": None}, "data.bvh_dir is not set"),
        ({"bvh_dir": "/nonexistent/bvh"}, "no such directory"),
    ],
)
def test_bad_options_are_named(broken, tmp_path, change, words):
    with pytest.raises(ProtocolError) as caught:
        resolve_source({**broken, **change}, tmp_path)
    assert words in str(caught.value)


def test_a_folder_needs_two_clips(cmu_dir, tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "one").mkdir()
    shutil.copy(cmu_dir / "09_01.bvh", tmp_path / "one")
    base = {"name": "cmu", "source": "cmu"}
    with pytest.raises(ProtocolError, match=r"no \.bvh files"):
        resolve_source({**base, "bvh_dir": str(tmp_path / "empty")}, tmp_path / "cache")
    with pytest.raises(ProtocolError, match=r"1 clip\(s\) imported; a protocol needs two"):
        resolve_source({**base, "bvh_dir": str(tmp_path / "one")}, tmp_path / "cache")
