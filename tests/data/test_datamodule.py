import pickle

import numpy as np
import pytest
import torch

from mmar.data.datamodule import MotionDataModule, held_out
from mmar.data.prepare import prepare
from tests.data.helpers import write_motion


@pytest.fixture
def store(tmp_path):
    root = tmp_path / "raw"
    names = [f"A/s{i}/t_poses.npz" for i in range(10)]
    for i, name in enumerate(names):
        write_motion(
            root / name, frames=30 + 20 * i, seed=i
        )  # 30 frames -> 14 at 60 fps: too short
    (root / "splits").mkdir()
    (root / "splits" / "train.txt").write_text("\n".join(names[:8]))
    (root / "splits" / "test.txt").write_text("\n".join(names[8:]))
    data = {"name": "toy", "source": "folder", "root": str(root), "tracked_joints": [15, 20, 21]}
    return prepare(data, tmp_path / "cache", workers=1, progress=False)


def test_training_windows_are_consecutive_frames_of_one_sequence(store):
    dm = MotionDataModule(
        store, window=20, windows_per_sequence=4, batch_size=16, val_fraction=0.25
    )
    batch = next(iter(dm.train_dataloader()))
    assert batch["targets"].shape == (16, 20, 22, 6) and batch["trackers"].shape == (16, 20, 3, 18)
    assert batch["positions"].shape == (16, 20, 22, 3) and batch["head"].shape == (16, 20, 4, 4)
    train = store.split("train")
    flat = torch.from_numpy(np.array(train.fields["targets"]))
    for window in batch["targets"]:
        start = int(torch.nonzero((flat == window[0]).all(-1).all(-1))[0])
        torch.testing.assert_close(flat[start : start + 20], window)
        seq = np.searchsorted(train.offsets, start, side="right") - 1
        assert start + 20 <= train.offsets[seq + 1], "a window crossed a sequence boundary"


def test_short_sequences_dropped_and_epoch_size(store):
    dm = MotionDataModule(store, window=20, windows_per_sequence=5, val_fraction=0.25)
    dataset = dm.train_dataset()
    assert store.split("train").lengths.min() < 20
    assert all(store.split("train").lengths[s] >= 20 for s in dataset.sequences)
    assert len(dataset) == 5 * len(dataset.sequences)


def test_validation_held_out_from_training(store):
    dm = MotionDataModule(store, val_fraction=0.25)
    assert len(dm.val_sequences) == 2 and not set(dm.val_sequences) & set(dm.train_sequences)
    item = next(iter(dm.val_dataloader()))
    assert item["targets"].shape[0] == 1 and item["name"][0] in store.split("train").names
    test = MotionDataModule(store, val_on_test=True)
    assert len(test.val_sequences) == 0
    assert next(iter(test.val_dataloader()))["name"][0] in store.split("test").names
    names = [f"x{i}" for i in range(50)]
    np.testing.assert_array_equal(held_out(names, 0.1), held_out(names, 0.1))
    assert held_out(names, 0.1).sum() == 5
    assert held_out(names[::-1], 0.1)[::-1].tolist() == held_out(names, 0.1).tolist()


def test_workers_map_the_store_instead_of_copying_it(store):
    dm = MotionDataModule(store, windows_per_sequence=2, batch_size=4, num_workers=2)
    blob = pickle.dumps(dm.train_dataset())
    assert len(blob) < 10_000 < store.split("train").fields["targets"].nbytes
    batches = list(dm.train_dataloader())
    assert sum(len(b["targets"]) for b in batches) == len(dm.train_dataset())
