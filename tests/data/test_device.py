"""The open device format, calibration (offsets, resampling, validity) and the mask input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.data.amass import SequenceError, load_sequence
from mmar.data.calibration import CalibrationConfig, Offset, device_features, fit_offsets, resample
from mmar.data.device import (
    OPENXR_TO_AMASS,
    UNITY_TO_AMASS,
    get_adapter,
    load_device_sequence,
    save_device_sequence,
    to_world,
    with_mask,
)
from mmar.data.gorp_sim import DEFAULT_OFFSETS, DeviceSimConfig, simulate
from tests.data.helpers import write_motion

TRACKED = (15, 20, 21)
CLEAN = {
    "rate": 60.0, "jitter_ms": 0.0, "latency_ms": 0.0, "position_noise_mm": 0.0,
    "rotation_noise_deg": 0.0, "dropout_rate": 0.0,
}  # fmt: skip


def _recording(tmp_path, skeleton, frames=120, **devices):
    body = load_sequence(write_motion(tmp_path / "m_poses.npz", frames=frames, fps=120.0))
    return simulate(body, "A/m_poses.npz", skeleton, DeviceSimConfig(**devices))


def _irregular_times(seconds=2.0, rate=72.0, seed=0):
    rng = np.random.default_rng(seed)
    ticks = np.arange(int(seconds * rate) + 1) / rate
    return ticks + rng.uniform(-0.3, 0.3, len(ticks)) / rate


# --- resampling and validity ------------------------------------------------------------------


def test_resampling_a_72hz_stream_is_exact_on_linear_motion():
    time = _irregular_times()
    frames = np.arange(0.05, 1.9, 1 / 60)
    start, speed = np.array([0.1, -0.4, 1.2]), np.array([0.7, 0.2, -0.3])
    omega = torch.tensor([0.4, -1.1, 0.6], dtype=torch.float64)  # rad/s, a constant-rate spin
    r0 = axis_angle_to_rotmat(torch.tensor([0.3, 0.2, -0.5], dtype=torch.float64))

    def spin(t):
        return r0 @ axis_angle_to_rotmat(torch.from_numpy(t)[:, None] * omega)

    position = torch.from_numpy(start + time[:, None] * speed)
    at = resample(time, spin(time), position, frames, max_gap=0.05)
    assert at.observed.all()
    np.testing.assert_allclose(at.position.numpy(), start + frames[:, None] * speed, atol=1e-12)
    np.testing.assert_allclose(at.rotation.numpy(), spin(frames).numpy(), atol=1e-12)


def test_dropouts_give_a_mask_and_filled_frames_never_nan():
    time = _irregular_times()
    lost = (time > 0.5) & (time < 0.9)
    position = np.where(lost[:, None], np.nan, time[:, None] * [1.0, 0.0, 0.0])
    rotation = np.where(lost[:, None, None], np.nan, np.eye(3))
    frames = np.arange(0.0, 2.0, 1 / 60) - 0.1  # frames before the first sample too
    keep = ~lost
    args = (time[keep], torch.from_numpy(rotation[keep]), torch.from_numpy(position[keep]))
    results = {
        fill: resample(*args, frames, max_gap=0.05, fill=fill) for fill in ("hold", "interpolate")
    }
    gap = (frames > time[keep][time[keep] < 0.5][-1]) & (frames < time[keep][time[keep] > 0.9][0])
    for at in results.values():
        assert not torch.isnan(at.position).any() and not torch.isnan(at.rotation).any()
        np.testing.assert_array_equal(at.observed, ~gap & (frames >= time[0]))
    hold, interpolate = (
        results["hold"].position[:, 0].numpy(),
        results["interpolate"].position[:, 0].numpy(),
    )
    last_valid = time[keep][time[keep] < 0.5][-1]
    np.testing.assert_allclose(hold[gap], last_valid)
    np.testing.assert_allclose(interpolate[gap], frames[gap], atol=1e-12)  # linear: bridged exactly
    np.testing.assert_allclose(hold[frames < time[0]], time[0])  # held back to the first sample


def test_offsets_fitted_on_a_simulated_sequence_recover_the_simulated_ones(tmp_path, skeleton):
    config = CalibrationConfig(offsets="sequence")
    exact = _recording(tmp_path, skeleton, **CLEAN, offsets=DEFAULT_OFFSETS)
    noisy = _recording(tmp_path, skeleton, latency_ms=0.0, dropout_rate=0.0)  # 72 Hz, noise, jitter
    for seq, position_tol, angle_tol in ((exact, 1e-9, 1e-7), (noisy, 1e-3, 0.3)):
        for device, fit in fit_offsets(seq, skeleton, TRACKED, config).items():
            truth, got = Offset.of(DEFAULT_OFFSETS[device]), fit.solve()
            assert np.abs(got.translation - truth.translation).max() < position_tol, device
            cos = (np.trace(got.rotation.T @ truth.rotation) - 1) / 2
            assert np.degrees(np.arccos(min(cos, 1.0))) < angle_tol, device


def test_calibration_removes_the_offsets(tmp_path, skeleton):
    """Known offsets, removed exactly: the device trackers equal the clean ones, whatever the offset."""
    seq = _recording(tmp_path, skeleton, **CLEAN, offsets=DEFAULT_OFFSETS)
    body = seq.body.at_60fps()
    from mmar.data.features import compute_features

    clean = compute_features(body.poses, body.trans, skeleton, TRACKED)
    fixed = {d: Offset.of(o) for d, o in DEFAULT_OFFSETS.items()}
    got = device_features(seq, skeleton, TRACKED, CalibrationConfig(offsets="fixed"), fixed)
    np.testing.assert_allclose(got.trackers[..., :18], clean.trackers, atol=1e-6)
    np.testing.assert_array_equal(got.trackers[..., 18], got.tracker_mask)
    np.testing.assert_array_equal(got.tracker_mask, 1.0)
    raw = device_features(
        seq, skeleton, TRACKED, CalibrationConfig(offsets="fixed"), {d: Offset() for d in fixed}
    )
    assert np.abs(raw.trackers[..., 12:15] - clean.trackers[..., 12:15]).max() > 0.05


def test_offset_attach_and_detach_are_inverse():
    offset = Offset.of(DEFAULT_OFFSETS["left"])
    rotation = axis_angle_to_rotmat(torch.randn(5, 3, dtype=torch.float64))
    position = torch.randn(5, 3, dtype=torch.float64)
    back = offset.detach(*offset.attach(rotation, position))
    torch.testing.assert_close(back[0], rotation)
    torch.testing.assert_close(back[1], position)
    np.testing.assert_allclose(Offset.of(offset.config()).rotation, offset.rotation, atol=1e-12)


# --- the open format --------------------------------------------------------------------------


def test_the_open_format_round_trips(tmp_path, skeleton):
    seq = _recording(tmp_path, skeleton, dropout_rate=2.0)
    path = tmp_path / "dev.npz"
    save_device_sequence(path, seq)
    with np.load(path, allow_pickle=False) as npz:
        assert np.isnan(
            npz["left_position"][~npz["left_valid"]]
        ).all()  # lost samples carry no pose
        assert npz["poses"].shape == (120, 156) and str(npz["right_kind"]) == "controller"
    back = get_adapter("open").read(path)
    np.testing.assert_array_equal(back.gt_time, seq.gt_time)
    np.testing.assert_array_equal(back.body.poses, seq.body.poses)
    for device, stream in seq.devices.items():
        got, valid = back.devices[device], stream.valid
        np.testing.assert_array_equal(got.valid, valid)
        np.testing.assert_allclose(got.position[valid], stream.position[valid])
        np.testing.assert_allclose(got.rotation[valid], stream.rotation[valid], atol=1e-12)
    assert load_sequence(path).poses.shape == (120, 22, 3)  # also a valid AMASS motion file


def _save_with(tmp_path, seq, **arrays):
    path = tmp_path / "dev.npz"
    save_device_sequence(path, seq)
    with np.load(path, allow_pickle=False) as npz:
        content = {k: npz[k] for k in npz.files}
    content.update(arrays)
    for key in [k for k, v in arrays.items() if v is None]:
        del content[key]
    np.savez(path, **content)
    return path


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"head_valid": None}, "missing key 'head_valid'"),
        ({"left_position": np.zeros((3, 3))}, "left_position must be"),
        ({"left_valid": None}, "missing key 'left_valid'"),
        ({"right_kind": np.array("tracker")}, "right_kind='tracker'"),
        ({"head_time": np.zeros((31, 2))}, "head_time must be"),
    ],
)
def test_bad_files_name_the_file_and_the_problem(tmp_path, skeleton, change, problem):
    seq = _recording(tmp_path, skeleton, frames=60, **CLEAN)
    path = _save_with(tmp_path, seq, **change)
    with pytest.raises(SequenceError, match=problem) as err:
        load_device_sequence(path)
    assert err.value.path == str(path)


def test_a_bodyless_file_is_refused_as_a_recording_without_ground_truth(tmp_path, skeleton):
    seq = _recording(tmp_path, skeleton, frames=60, **CLEAN)
    path = _save_with(tmp_path, seq, poses=None, trans=None, mocap_framerate=None)
    problem = "no ground-truth body \\(missing poses, trans\\).*load_recording.*need the body"
    for read in (load_device_sequence, get_adapter("open").read):  # what preparation calls
        with pytest.raises(SequenceError, match=problem) as err:
            read(path)
        assert err.value.path == str(path)
    with pytest.raises(SequenceError, match="no such file"):
        load_device_sequence(tmp_path / "missing.npz")


def test_bad_samples_are_refused(tmp_path, skeleton):
    seq = _recording(tmp_path, skeleton, frames=60, **CLEAN)
    left = seq.devices["left"]
    n = len(left)
    cases = {
        "not strictly increasing": replace(left, time=left.time[::-1].copy()),
        "NaN/Inf in a valid sample": replace(left, position=np.full((n, 3), np.nan)),
        "no valid sample": replace(left, valid=np.zeros(n, bool)),
    }
    for problem, stream in cases.items():
        path = tmp_path / f"{problem}.npz"
        save_device_sequence(path, replace(seq, devices={**seq.devices, "left": stream}))
        with pytest.raises(SequenceError, match=problem):
            load_device_sequence(path)
    path = _save_with(tmp_path, seq, left_valid=np.ones(n, np.int8))
    with pytest.raises(SequenceError, match="expected bool"):
        load_device_sequence(path)
    quat = np.tile([0.0, 0.0, 0.0, 2.0], (n, 1))
    with pytest.raises(SequenceError, match="not a unit quaternion"):
        load_device_sequence(_save_with(tmp_path, seq, left_orientation=quat))
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(SequenceError, match=r"not an \.npz"):
        load_device_sequence(tmp_path / "x.npz")


def test_adapters_by_name_or_import_path():
    assert type(get_adapter("mmar.data.device:OpenFormatAdapter")).__name__ == "OpenFormatAdapter"
    with pytest.raises(ValueError, match="unknown; registered: open"):
        get_adapter("gorp_v0")
    with pytest.raises(ValueError, match="cannot import"):
        get_adapter("mmar.data.device:Nope")


def test_world_conversions_put_up_on_z():
    up = np.array([[0.0, 1.0, 0.0]])  # Y-up in both OpenXR and Unity
    spin = axis_angle_to_rotmat(torch.tensor([[0.0, 0.5, 0.0]], dtype=torch.float64)).numpy()
    for basis, forward in ((OPENXR_TO_AMASS, [0.0, 0.0, -1.0]), (UNITY_TO_AMASS, [0.0, 0.0, 1.0])):
        rotation, position = to_world(spin, up, basis)
        np.testing.assert_allclose(position, [[0.0, 0.0, 1.0]], atol=1e-15)
        np.testing.assert_allclose(basis @ forward, [0.0, 1.0, 0.0], atol=1e-15)  # forward = +y
        assert np.isclose(np.linalg.det(rotation[0]), 1.0)
        np.testing.assert_allclose(
            rotation[0] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-15
        )  # yaw


def test_with_mask_appends_the_mask_as_a_channel():
    trackers = torch.randn(2, 20, 3, 18)
    mask = (torch.rand(2, 20, 3) > 0.5).float()
    assert with_mask({"trackers": trackers, "tracker_mask": mask}) is trackers
    got = with_mask({"trackers": trackers, "tracker_mask": mask}, 19)
    assert got.shape == (2, 20, 3, 19)
    torch.testing.assert_close(got[..., 18], mask)
    torch.testing.assert_close(got[..., :18], trackers)
    assert (with_mask({"trackers": trackers}, 19)[..., 18] == 1).all()  # clean data: all observed
    assert with_mask({"trackers": got, "tracker_mask": mask}, 19) is got  # applied once only
    with pytest.raises(ValueError, match="18 or 19"):
        with_mask({"trackers": trackers}, 20)
    with pytest.raises(ValueError, match="does not match"):
        with_mask({"trackers": trackers, "tracker_mask": mask[:, :5]}, 19)


def test_bad_calibration_settings():
    for bad, match in (
        ({"offsets": "guess"}, "offsets"),
        ({"fill": "zero"}, "fill"),
        ({"max_gap": 0}, "max_gap"),
    ):
        with pytest.raises(ValueError, match=match):
            CalibrationConfig(**bad)
    with pytest.raises(ValueError, match="unknown devices"):
        CalibrationConfig(offsets="fixed", fixed={"pelvis": {}}).fixed_offsets()
    with pytest.raises(ValueError, match="unknown keys"):
        Offset.of({"translation": [0, 0, 0], "quat": [0, 0, 0, 1]})
