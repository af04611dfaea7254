"""Tracker recordings: the npz/CSV format, resampling to 60 fps, and features equal to preparation's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mmar.body.rotations import relative_rotation, rotmat_to_axis_angle
from mmar.data.amass import SequenceError, load_sequence
from mmar.data.calibration import Offset
from mmar.data.device import save_device_sequence
from mmar.data.features import compute_features
from mmar.data.gorp_sim import DEFAULT_OFFSETS, DeviceSimConfig, simulate
from mmar.data.recording import (
    RecordingError,
    TrackerRecording,
    TrackerStream,
    load_recording,
    pose_features,
    recording_from_body,
    save_recording,
    save_recording_csv,
)
from mmar.data.synthetic import synthesize_take
from mmar.data.synthetic_motions import Segment, Style
from tests.data.helpers import write_motion

S1, S2 = (15, 20, 21), (0, 15, 20, 21)
NAMES = {S1: ("head", "left", "right"), S2: ("pelvis", "head", "left", "right")}


def _walk(fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Three seconds of synthetic walking: body ``poses [N, 22, 3]`` and ``trans [N, 3]``."""
    rng = np.random.default_rng(0)
    poses, trans = synthesize_take(rng, Style.sample(rng), (Segment("walk", 0.0, 3.0),), fps)
    return poses[:, :66].reshape(-1, 22, 3), trans


def _subsampled(recording: TrackerRecording, index: np.ndarray) -> TrackerRecording:
    streams = {
        name: TrackerStream(s.time[index], s.rotation[index], s.position[index], s.valid[index])
        for name, s in recording.streams.items()
    }
    return TrackerRecording(recording.path, streams)


# --- the key property: a recording of a body gives that body's features ------------------------


@pytest.mark.parametrize("tracked", [S1, S2])
def test_a_recording_of_a_body_gives_the_prepared_features(tmp_path, skeleton, tracked):
    poses, trans = _walk(120.0)
    truth = compute_features(poses[::2], trans[::2], skeleton, tracked)  # as preparation does
    recording = recording_from_body(poses, trans, 120.0, skeleton, NAMES[tracked])
    save_recording(tmp_path / "take.npz", recording)
    save_recording_csv(tmp_path / "take.csv", recording)
    for name in ("take.npz", "take.csv"):
        back = load_recording(tmp_path / name)
        assert back.source_fps == pytest.approx(120.0)
        trackers, head, mask = pose_features(back.at_fps(tracked, 60.0))
        assert trackers.shape == truth.trackers.shape and head.shape == truth.head.shape
        np.testing.assert_allclose(trackers, truth.trackers, rtol=0, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(head, truth.head, rtol=0, atol=1e-6, err_msg=name)
        np.testing.assert_array_equal(mask, 1.0)


def _peak_acceleration(recording: TrackerRecording) -> float:
    """The largest linear (m/s^2) or angular (rad/s^2) acceleration of a uniformly sampled recording."""
    peaks = []
    for stream in recording.streams.values():
        dt = stream.time[1] - stream.time[0]
        peaks.append(np.linalg.norm(np.diff(stream.position, 2, axis=0), axis=1).max() / dt**2)
        rotation = torch.from_numpy(stream.rotation)
        spin = rotmat_to_axis_angle(relative_rotation(rotation[:-1], rotation[1:])).numpy()
        peaks.append(np.linalg.norm(np.diff(spin, axis=0), axis=1).max() / dt**2)
    return max(peaks)


def test_other_and_irregular_rates_resample_to_the_60fps_truth(skeleton):
    poses, trans = _walk(360.0)  # the truth between the samples, at 6 frames per 60 fps frame
    dense = recording_from_body(poses, trans, 360.0, skeleton)
    acceleration = _peak_acceleration(dense)
    jitter = np.cumsum(np.r_[0, np.random.default_rng(1).integers(3, 6, len(trans))])
    cases = {
        "90 Hz": recording_from_body(poses[::4], trans[::4], 90.0, skeleton),
        "jittered ~90 Hz": _subsampled(dense, jitter[jitter < len(trans)]),
    }
    for case, recording in cases.items():
        # Linear interpolation and slerp miss at most h^2 / 8 times the peak (linear or angular)
        # acceleration over the longest step h; a feature value errs by at most twice that (the
        # velocities and deltas difference two frames, a 6D entry moves by at most the angle).
        # 1.25: the 360 Hz estimate of the peak may fall short of it.
        step = max(np.diff(s.time).max() for s in recording.streams.values())
        bound = 2 * step**2 / 8 * acceleration * 1.25
        assert bound < 0.01, case  # ~1 cm / 0.6 degree at most: the check means something
        poses_60 = recording.at_fps(S1, 60.0)
        trackers, head, mask = pose_features(poses_60)
        truth = compute_features(
            poses[::6][: len(poses_60)], trans[::6][: len(poses_60)], skeleton, S1
        )
        assert len(trackers) == len(truth.trackers) >= 178, case
        np.testing.assert_array_equal(mask, 1.0)
        assert np.abs(trackers - truth.trackers).max() <= bound, case
        assert np.abs(head - truth.head).max() <= bound, case


def test_known_device_offsets_are_removed(tmp_path, skeleton):
    poses, trans = _walk(60.0)
    truth = compute_features(poses, trans, skeleton, S1)
    joints = recording_from_body(poses, trans, 60.0, skeleton)
    offsets = {name: Offset.of(DEFAULT_OFFSETS[name]) for name in NAMES[S1]}
    streams = {}
    for name, stream in joints.streams.items():
        rotation, position = offsets[name].attach(
            torch.from_numpy(stream.rotation), torch.from_numpy(stream.position)
        )
        streams[name] = TrackerStream(stream.time, rotation.numpy(), position.numpy(), stream.valid)
    save_recording(tmp_path / "devices.npz", TrackerRecording("devices", streams))
    devices = load_recording(tmp_path / "devices.npz")
    trackers, head, _ = pose_features(devices.at_fps(S1, offsets=offsets))
    np.testing.assert_allclose(trackers, truth.trackers, rtol=0, atol=1e-6)
    np.testing.assert_allclose(head, truth.head, rtol=0, atol=1e-6)
    raw, _, _ = pose_features(devices.at_fps(S1))
    assert np.abs(raw[..., 12:15] - truth.trackers[..., 12:15]).max() > 0.05


def test_a_bodyless_device_file_is_a_recording(tmp_path, skeleton):
    body = load_sequence(write_motion(tmp_path / "m_poses.npz", frames=120, fps=120.0))
    clean = {"rate": 60.0, "jitter_ms": 0.0, "latency_ms": 0.0, "position_noise_mm": 0.0}
    config = DeviceSimConfig(**clean, rotation_noise_deg=0.0, dropout_rate=0.0)
    save_device_sequence(tmp_path / "dev.npz", simulate(body, "m", skeleton, config))
    with np.load(tmp_path / "dev.npz", allow_pickle=False) as npz:
        body_keys = {"poses", "trans", "mocap_framerate", "gender", "betas", "gt_time"}
        np.savez(tmp_path / "headset.npz", **{k: npz[k] for k in npz.files if k not in body_keys})
    recording = load_recording(tmp_path / "headset.npz")  # per-device clocks, kind ignored
    assert list(recording.streams) == ["head", "left", "right"]
    offsets = {d: Offset.of(o) for d, o in DEFAULT_OFFSETS.items()}
    trackers, _, mask = pose_features(recording.at_fps(S1, offsets=offsets))
    at_60 = body.at_60fps()
    truth = compute_features(at_60.poses, at_60.trans, skeleton, S1)
    # The devices sample [0, 1] s, the body's 60 fps frames end at 118/120 s.
    np.testing.assert_allclose(trackers[: len(truth)], truth.trackers, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(mask, 1.0)


# --- the formats --------------------------------------------------------------------------------


def _small(skeleton, frames: int = 10) -> TrackerRecording:
    poses, trans = _walk(60.0)
    return recording_from_body(poses[:frames], trans[:frames], 60.0, skeleton)


def test_lost_samples_and_own_clocks_round_trip(tmp_path, skeleton):
    recording = _small(skeleton)
    head = recording.streams["head"]
    head.valid[3:5] = False
    save_recording_csv(tmp_path / "r.csv", recording)
    rows = (tmp_path / "r.csv").read_text().splitlines()
    assert rows[4].split(",")[1:8] == [""] * 7  # not tracked: empty cells
    for back in (load_recording(tmp_path / "r.csv"), _saved(tmp_path, recording)):
        np.testing.assert_array_equal(back.streams["head"].valid, head.valid)
        np.testing.assert_allclose(
            back.streams["head"].rotation[head.valid], head.rotation[head.valid], atol=1e-12
        )
        poses = back.at_fps(S1, 60.0, max_gap=0.02)
        np.testing.assert_array_equal(poses.observed[:, 0], ~np.isin(np.arange(10), (3, 4)))
    recording.streams["left"].time = recording.streams["left"].time + 0.004  # a clock of its own
    back = _saved(tmp_path, recording)
    np.testing.assert_array_equal(back.streams["left"].time, recording.streams["left"].time)
    with np.load(tmp_path / "r.npz") as npz:
        assert "left_time" in npz.files and "time" not in npz.files
    with pytest.raises(ValueError, match="different clocks"):
        save_recording_csv(tmp_path / "r.csv", recording)


def _saved(tmp_path, recording: TrackerRecording) -> TrackerRecording:
    save_recording(tmp_path / "r.npz", recording)
    return load_recording(tmp_path / "r.npz")


def test_a_handwritten_csv_with_a_valid_column(tmp_path):
    lines = ["time,head_px,head_py,head_pz,head_qx,head_qy,head_qz,head_qw,head_valid"]
    lines += [f"{t / 90},0,0,{1.6 + t / 100},0,0,0,1,{int(t != 2)}" for t in range(5)]
    (tmp_path / "h.csv").write_text("\n".join(lines) + "\n")
    head = load_recording(tmp_path / "h.csv").streams["head"]
    np.testing.assert_array_equal(head.valid, [True, True, False, True, True])
    np.testing.assert_allclose(head.rotation[head.valid], np.tile(np.eye(3), (4, 1, 1)))


def test_a_slightly_off_unit_quaternion_is_renormalised(tmp_path, skeleton):
    recording = _small(skeleton)
    save_recording(tmp_path / "r.npz", recording)
    arrays = dict(np.load(tmp_path / "r.npz"))
    arrays["left_orientation"] = arrays["left_orientation"] * 1.005
    np.savez(tmp_path / "r.npz", **arrays)
    back = load_recording(tmp_path / "r.npz").streams["left"]
    np.testing.assert_allclose(back.rotation, recording.streams["left"].rotation, atol=1e-12)


# --- what is refused, and how it says so ----------------------------------------------------------


def test_a_missing_tracker_is_named(skeleton):
    recording = _small(skeleton)
    with pytest.raises(RecordingError, match="no 'pelvis' tracker \\(joint 0\\)") as err:
        recording.at_fps(S2)
    assert isinstance(err.value, SequenceError)  # batch jobs report and skip it
    with pytest.raises(ValueError, match="joint 7 has no tracker"):
        recording.at_fps((7, 15))
    with pytest.raises(ValueError, match="the head \\(joint 15\\)"):
        pose_features(recording.at_fps((20, 21)))


def _csv(tmp_path, skeleton, edit) -> Path:
    save_recording_csv(tmp_path / "r.csv", _small(skeleton))
    rows = (tmp_path / "r.csv").read_text().splitlines()
    (tmp_path / "r.csv").write_text("\n".join(edit(rows)) + "\n")
    return tmp_path / "r.csv"


def _cells(rows, line, column, value):
    cells = rows[line].split(",")
    cells[column] = value
    return [*rows[:line], ",".join(cells), *rows[line + 1 :]]


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (
            lambda r: [r[0].replace("head_px", "haed_px"), *r[1:]],
            "bad header.*unknown: \\['haed_px'\\]",
        ),
        (lambda r: [r[0].replace("time", "t"), *r[1:]], "bad header"),
        (lambda r: [",".join(c.split(",")[:-1]) for c in r], "missing columns \\['right_qw'\\]"),
        (lambda r: [r[0], r[2], r[1], *r[3:]], "time must be finite and strictly increasing"),
        (lambda r: _cells(r, 3, 2, "nan"), "the head tracker has NaN/Inf in a valid sample"),
        (lambda r: _cells(r, 3, 2, "1,5"), "line 4 has 23 cells, the header 22"),
        (lambda r: _cells(r, 3, 2, "abc"), "line 4, column head_py: 'abc' is not a number"),
        (lambda r: _cells(r, 5, 7, "2.0"), "head_qx..qw\\[4\\] is not a unit quaternion"),
        (lambda r: r[:2], "the head tracker has 1 valid sample; at least 2"),
    ],
)
def test_bad_csv_files_name_the_file_and_the_problem(tmp_path, skeleton, edit, problem):
    path = _csv(tmp_path, skeleton, edit)
    with pytest.raises(RecordingError, match=problem) as err:
        load_recording(path)
    assert err.value.path == str(path)


def test_bad_npz_files_name_the_file_and_the_problem(tmp_path, skeleton):
    save_recording(tmp_path / "r.npz", _small(skeleton))
    good = dict(np.load(tmp_path / "r.npz"))
    nan = good["left_position"].copy()
    nan[2, 0] = np.nan
    cases = {
        "missing key 'head_orientation'": {"head_orientation": None},
        "missing key 'head_time' \\(or a shared 'time'\\)": {"time": None},
        "time must be finite and strictly increasing": {"time": good["time"][::-1].copy()},
        "the left tracker has NaN/Inf in a valid sample": {"left_position": nan},
        "the left tracker has NaN": {"left_position": nan, "left_valid": None},  # valid by default
        "left_orientation\\[0\\] is not a unit quaternion": {
            "left_orientation": good["left_orientation"] * 2
        },
        "right_valid has dtype int8": {"right_valid": np.ones(10, np.int8)},
    }
    for problem, change in cases.items():
        arrays = {**good, **change}
        np.savez(tmp_path / "bad.npz", **{k: v for k, v in arrays.items() if v is not None})
        with pytest.raises(RecordingError, match=problem):
            load_recording(tmp_path / "bad.npz")
    nan[:, 0] = np.nan  # lost samples carry no pose: NaN is fine where not valid
    np.savez(
        tmp_path / "lost.npz", **{**good, "left_position": nan, "left_valid": ~np.isnan(nan[:, 0])}
    )
    with pytest.raises(RecordingError, match="the left tracker has no valid sample"):
        load_recording(tmp_path / "lost.npz")
    motion = write_motion(tmp_path / "motion.npz")
    with pytest.raises(RecordingError, match="no tracker: expected <t>_position"):
        load_recording(motion)
    with pytest.raises(RecordingError, match=r"expected \.npz or \.csv"):
        load_recording(motion.rename(tmp_path / "motion.bvh"))
    with pytest.raises(RecordingError, match="no such file"):
        load_recording(tmp_path / "nothing.npz")


def test_trackers_that_do_not_overlap_give_no_frames(skeleton):
    recording = _small(skeleton)
    recording.streams["left"].time = recording.streams["left"].time + 10.0
    with pytest.raises(RecordingError, match=r"overlap for 0\.0000 s"):
        recording.at_fps(S1)
