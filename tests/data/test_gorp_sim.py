"""``data=gorp_sim`` and ``data=gorp``: simulated devices prepared through the device reader."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mmar.config import compose
from mmar.data.amass import load_sequence
from mmar.data.calibration import Offset
from mmar.data.datamodule import MotionDataModule
from mmar.data.device import save_device_sequence
from mmar.data.gorp_sim import DEFAULT_OFFSETS, DeviceSimConfig, simulate
from mmar.data.prepare import prepare
from mmar.data.protocols import ProtocolError
from mmar.utils import plain
from tests.data.helpers import write_motion

NAMES = {"train": [f"A/s{i}_poses.npz" for i in range(4)], "test": ["A/t_poses.npz"]}
ZERO = {"translation": [0.0, 0.0, 0.0], "rotation_deg": [0.0, 0.0, 0.0]}
CLEAN = {
    "rate": 60.0, "jitter_ms": 0.0, "latency_ms": 0.0, "position_noise_mm": 0.0,
    "rotation_noise_deg": 0.0, "dropout_rate": 0.0, "offsets": {d: ZERO for d in DEFAULT_OFFSETS},
}  # fmt: skip


def _write_folder(root, frames=90):
    for i, name in enumerate(n for names in NAMES.values() for n in names):
        write_motion(root / name, frames=frames + 11 * i, seed=i)
    (root / "splits").mkdir()
    for split, names in NAMES.items():
        (root / "splits" / f"{split}.txt").write_text("\n".join(names) + "\n")


@pytest.fixture
def folder(tmp_path):
    root = tmp_path / "raw"
    _write_folder(root)
    return {"source": "folder", "root": str(root)}


def _data(base, **overrides):
    data = plain(compose("train", ["data=gorp_sim"]).data)
    data["base"] = base
    for key, value in overrides.items():
        data[key] = {**data[key], **value} if isinstance(value, dict) else value
    return data


def _prepare(data, cache):
    return prepare(data, cache, workers=1, progress=False)


def test_with_every_degradation_off_the_features_are_the_clean_ones(folder, tmp_path):
    cache = tmp_path / "cache"
    clean = _prepare({**folder, "name": "clean", "tracked_joints": [15, 20, 21]}, cache)
    device = _prepare(_data(folder, devices=CLEAN), cache)
    assert device.manifest["protocol"] == "gorp_sim"
    for split in ("train", "test"):
        a, b = clean.split(split), device.split(split)
        assert a.names == b.names
        for key, value in a.fields.items():
            got = b.fields[key][..., :18] if key == "trackers" else b.fields[key]
            np.testing.assert_allclose(got, value, atol=1e-6, err_msg=key)
        np.testing.assert_array_equal(b.fields["tracker_mask"], 1.0)
        np.testing.assert_array_equal(b.fields["trackers"][..., 18], 1.0)  # the mask, as a channel
    assert "tracker_mask" not in clean.split("train").fields


def test_device_conditions_reach_the_batches(folder, tmp_path):
    data = _data(folder, devices={"dropout_rate": 3.0, "dropout_seconds": 0.3})
    store = _prepare(data, tmp_path / "cache")
    split = store.split("train")
    assert all(np.isfinite(v).all() for v in split.fields.values())
    mask = split.fields["tracker_mask"]
    assert mask.shape == (split.num_frames, 3) and 0 < mask[:, 1:].mean() < 1
    assert mask[:, 0].all()  # the headset keeps tracking (head_dropout_rate 0)
    raw = json.loads((store.path / "manifest.json").read_text())["sources"]
    assert raw[NAMES["train"][0]]["observed"]["head"] == 1.0
    module = MotionDataModule(store, window=20, windows_per_sequence=2, batch_size=4)
    batch = next(iter(module.train_dataloader()))
    assert batch["tracker_mask"].shape == (4, 20, 3) and batch["trackers"].shape == (4, 20, 3, 19)


def test_training_split_offsets_recover_the_simulated_ones(folder, tmp_path):
    cache = tmp_path / "cache"
    _prepare(_data(folder, devices={"latency_ms": 0.0}), cache)
    (record,) = (cache / "raw").glob("offsets-*.json")
    fitted = json.loads(record.read_text())["offsets"]
    for device, values in fitted.items():
        got, truth = Offset.of(values), Offset.of(DEFAULT_OFFSETS[device])
        assert np.abs(got.translation - truth.translation).max() < 1e-3, device
        assert np.abs(got.rotation - truth.rotation).max() < 5e-3, device


def test_simulation_is_deterministic_by_seed_and_name(tmp_path, skeleton):
    body = load_sequence(write_motion(tmp_path / "m.npz", frames=60))
    config = DeviceSimConfig(dropout_rate=2.0)

    def draw(name="A/m.npz", **changes):
        seq = simulate(body, name, skeleton, DeviceSimConfig(**{**vars(config), **changes}))
        return np.concatenate([seq.devices["left"].time, seq.devices["left"].position[:, 0]])

    np.testing.assert_array_equal(draw(), draw())
    assert not np.array_equal(draw(), draw(seed=1), equal_nan=True)
    assert not np.array_equal(draw(), draw("A/other.npz"), equal_nan=True)
    times = simulate(body, "A/m.npz", skeleton, config).devices["head"].time
    assert np.isclose(np.diff(times).mean(), 1 / 72, rtol=0.01) and (np.diff(times) > 0).all()


def test_gorp_reads_a_directory_in_the_open_format(tmp_path, skeleton):
    root = tmp_path / "gorp"
    for i, name in enumerate(n for names in NAMES.values() for n in names):
        body = load_sequence(write_motion(tmp_path / "src" / name, frames=80, seed=i))
        save_device_sequence(root / name, simulate(body, name, skeleton, DeviceSimConfig()))
    (root / "splits").mkdir()
    for split, names in NAMES.items():
        (root / "splits" / f"{split}.txt").write_text("\n".join(names))
    data = plain(compose("train", ["data=gorp", f"data.device_dir={root}"]).data)
    fixed = {"offsets": "fixed", "fixed": DEFAULT_OFFSETS}
    stores = [_prepare({**data, "calibration": c}, tmp_path / "cache") for c in ({}, fixed)]
    assert stores[0].path != stores[1].path  # the calibration is part of the store's identity
    for store in stores:
        assert store.manifest["counts"] == {"train": 4, "test": 1}
        assert store.split("test").fields["tracker_mask"].shape[1] == 3
    with pytest.raises(ProtocolError, match="no device tracks joints"):
        _prepare({**data, "tracked_joints": [0, 15, 20, 21]}, tmp_path / "cache")
    with pytest.raises(ProtocolError, match="device_dir is not set"):
        _prepare({**data, "device_dir": None}, tmp_path / "cache")
    with pytest.raises(ProtocolError, match="calibration"):
        _prepare({**data, "calibration": {"fill": "zeros"}}, tmp_path / "cache")


def test_gorp_sim_on_the_cmu_clips(cmu_dir, tmp_path):
    cache = tmp_path / "cache"
    overrides = [f"data.bvh_dir={cmu_dir}"]
    clean = _prepare(plain(compose("train", ["data=cmu", *overrides]).data), cache)
    data = plain(compose("train", ["data=gorp_sim_cmu", f"data.base.bvh_dir={cmu_dir}"]).data)
    device = _prepare(data, cache)
    assert data["val_fraction"] == 0.1 and data["tracker_dim"] == 19
    for split in ("train", "test"):
        a, b = clean.split(split), device.split(split)
        assert a.names == b.names and a.num_frames == b.num_frames
        np.testing.assert_array_equal(a.fields["targets"], b.fields["targets"])
        error = np.abs(a.fields["trackers"][..., 12:15] - b.fields["trackers"][..., 12:15])
        assert 1e-4 < np.median(error) < 0.02  # device conditions: millimetres to centimetres
