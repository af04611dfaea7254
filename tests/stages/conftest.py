"""What the stage tests share: a toy folder store, its data section, one torch thread, and a
Trainer with nothing written and nothing printed."""

from __future__ import annotations

import lightning as L
import pytest
import torch

from mmar.data.prepare import prepare
from tests.data.helpers import write_motion

QUIET = dict(
    accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
    enable_model_summary=False,
)  # fmt: skip


def quiet_trainer(**options) -> L.Trainer:
    return L.Trainer(**{**QUIET, **options})


@pytest.fixture
def one_thread():
    """Step times of a tiny model are dominated by thread synchronisation on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Five training sequences of 49 to 69 frames (60 fps) and one test sequence."""
    root = tmp_path_factory.mktemp("raw")
    names = {"train": [f"A/s{i}/take_poses.npz" for i in range(5)], "test": ["A/t/take_poses.npz"]}
    (root / "splits").mkdir()
    for split, files in names.items():
        for i, name in enumerate(files):
            write_motion(root / name, frames=100 + 10 * i, seed=i + 7 * (split == "test"))
        (root / "splits" / f"{split}.txt").write_text("\n".join(files) + "\n")
    data = {"name": "toy", "source": "folder", "root": str(root), "tracked_joints": [15, 20, 21]}
    return prepare(data, tmp_path_factory.mktemp("cache"), workers=1, progress=False)


@pytest.fixture(scope="module")
def data(store):
    rest = store.manifest["skeleton"]["rest_joints"]
    return {"tracked_joints": [15, 20, 21], "rest_joints": rest, "fps": 60, "window": 20}
