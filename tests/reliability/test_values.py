"""Issue 16, values: every array is checked finite in the store's dtype (float32) and within the
physical bounds of :mod:`mmar.data.amass`; a bad value is a per-file error naming the file, the
problem and the first bad frame; one bad file cannot poison a dataset (its store, the device
offsets); a run whose test metrics are not finite is recorded as failed, naming the sequences.

Every file here is small and generated in ``tmp_path``.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch

from mmar.config import compose
from mmar.data.amass import (
    MAX_ANGLE_RAD,
    MAX_POSITION_M,
    SequenceError,
    load_sequence,
    save_sequence,
)
from mmar.data.bvh import SMPL_MAP, SMPL_UNIT_M, BvhError, import_bvh, read_bvh, write_bvh
from mmar.data.calibration import (
    MAX_DEVICE_DISTANCE_M,
    CalibrationConfig,
    DeviceReader,
    OffsetFit,
    device_features,
    fit_offsets,
)
from mmar.data.device import load_device_sequence, save_device_sequence
from mmar.data.gorp_sim import DeviceSimConfig, simulate
from mmar.data.prepare import prepare
from mmar.data.recording import (
    RecordingError,
    load_recording,
    recording_from_body,
    save_recording,
    save_recording_csv,
)
from mmar.eval.evaluate import EvalResult
from mmar.results import RunFailed, failure_record, load_records, train_record
from mmar.tables.inputs import records_frame
from mmar.utils import plain
from tests.data.helpers import smooth_motion, write_motion

TRACKED = (15, 20, 21)
DBL_MAX = float(np.finfo(np.float64).max)
INF32 = r"which float32 \(the store's dtype\) holds as Inf"


def _raises(error, match, load, path):
    """``load(path)`` raises ``error`` whose message starts with the file and matches ``match``."""
    with pytest.raises(error, match=match) as caught:
        load(path)
    assert caught.value.path == str(path) and str(caught.value).startswith(f"{path}: ")
    return caught.value


# --- AMASS motion files -------------------------------------------------------------------------


def _amass(tmp_path, name="bad_poses.npz", **changes) -> Path:
    path = write_motion(tmp_path / "good_poses.npz", frames=20, fps=60.0)
    arrays = {**dict(np.load(path)), **changes}
    np.savez(tmp_path / name, **{k: v for k, v in arrays.items() if v is not None})
    return tmp_path / name


def _at(shape, index, value, base=None):
    array = np.zeros(shape) if base is None else base.copy()
    array[index] = value
    return array


AMASS_CASES = {
    "trans 1e200": ({"trans": _at((20, 3), (3, 1), 1e200)}, rf"trans has 1e\+200 \(first at frame 3\), {INF32}"),
    "poses DBL_MAX": ({"poses": _at((20, 156), (5, 4), DBL_MAX)}, rf"poses has 1.8e\+308 \(first at frame 5\), {INF32}"),
    "trans -inf": ({"trans": _at((20, 3), (7, 0), -np.inf)}, r"trans has NaN/Inf \(first at frame 7\)"),
    "trans 5 km": ({"trans": _at((20, 3), (2, 2), 5000.0)}, r"trans has magnitude 5e\+03 m, beyond MAX_POSITION_M = 1000 m \(first at frame 2\)"),
    "poses 5000 rad": ({"poses": _at((20, 156), (9, 0), 5000.0)}, r"poses has magnitude 5e\+03 rad, beyond MAX_ANGLE_RAD = 1000 rad \(first at frame 9\)"),
    "hand poses 1e39": ({"poses": _at((20, 156), (4, 150), 1e39)}, rf"poses has 1e\+39 \(first at frame 4\), {INF32}"),
    "empty gender": ({"gender": np.array([], dtype="<U4")}, r"gender must be one string .* got 0 value\(s\) of dtype <U4"),
    "two genders": ({"gender": np.array(["male", "female"])}, r"gender must be one string .* got 2 value\(s\)"),
    "numeric gender": ({"gender": np.float64(1.0)}, r"gender must be one string .* dtype float64"),
    "string betas": ({"betas": np.array(["0.1", "x"])}, r"betas has dtype <U3, expected numbers"),
    "betas 1e300": ({"betas": _at((16,), 3, 1e300)}, rf"betas has 1e\+300 \(first at beta 3\), {INF32}"),
    "string trans": ({"trans": np.zeros((20, 3)).astype(str)}, r"trans has dtype <U32, expected floats"),
}  # fmt: skip


@pytest.mark.parametrize("case", AMASS_CASES)
def test_a_bad_value_in_an_amass_file_is_its_own_error(tmp_path, case):
    change, message = AMASS_CASES[case]
    _raises(SequenceError, message, load_sequence, _amass(tmp_path, **change))


def test_real_extremes_still_load(tmp_path):
    """Unwrapped angles (a root that turned 20 times) and a 900 m walk are within the bounds."""
    poses, trans = smooth_motion(20)
    poses[:, 0] += 40 * np.pi  # ~126 rad, the same rotation as the smooth one
    trans[:, 0] += 900.0
    save_sequence(tmp_path / "far_poses.npz", poses, trans, 60.0, gender="female")
    seq = load_sequence(tmp_path / "far_poses.npz")
    assert seq.gender == "female" and np.abs(seq.poses).max() < MAX_ANGLE_RAD
    assert np.linalg.norm(seq.trans, axis=1).max() < MAX_POSITION_M
    assert np.isfinite(seq.trans.astype(np.float32)).all()


# --- BVH ----------------------------------------------------------------------------------------


def _bvh(tmp_path, edit) -> Path:
    """An SMPL-skeleton BVH (mmar's writer, centimetres) with ``edit(lines)`` applied."""
    poses, trans = smooth_motion(6)
    path = write_bvh(tmp_path / "clip.bvh", poses.reshape(6, 22, 3), trans, 60.0)
    lines = path.read_text().splitlines()
    edit(lines, lines.index("MOTION") + 3)  # the first motion line's index
    path.write_text("\n".join(lines) + "\n")
    return path


def _value(row: int, column: int, value: str):
    def edit(lines, motion):
        cells = lines[motion + row].split()
        cells[column] = value
        lines[motion + row] = " ".join(cells)

    return edit


def _offset(value: str):
    def edit(lines, motion):
        at = next(i for i, line in enumerate(lines) if line.strip().startswith("OFFSET"))
        lines[at] = f"\tOFFSET {value} 0 0"

    return edit


def _import(path: Path) -> None:
    import_bvh(
        path, path.with_suffix(".npz"), joint_map=SMPL_MAP, scale=SMPL_UNIT_M, calibration=None
    )


BVH_CASES = {
    # (edit, message; the line is 1-based: MOTION at n, its first motion line at n + 3)
    "root at 1e300": (_value(2, 0, "1e300"), r"line \d+: motion value 1e\+300 \(pelvis Xposition\) is Inf as float32"),
    "root offset 1e300": (_offset("1e300"), r"line 4: OFFSET of 'pelvis': '1e300' is not finite as float32"),
    "rotation 1e7 deg": (_value(1, 4, "1e7"), r"line \d+: pelvis Yrotation 1e\+07 deg beyond \+-57296 deg"),
    "root at 1e30 cm": (_value(3, 1, "1e30"), r"trans \(m, at scale 0.01 m per unit\) has magnitude 1e\+28 m, beyond MAX_POSITION_M = 1000 m \(first at motion frame 3\)"),
}  # fmt: skip


@pytest.mark.parametrize("case", BVH_CASES)
def test_a_bad_value_in_a_bvh_file_is_its_own_error(tmp_path, case):
    edit, message = BVH_CASES[case]
    path = _bvh(tmp_path, edit)
    _raises(BvhError, message, _import, path)
    assert not path.with_suffix(".npz").exists()  # nothing written


def test_a_bvh_error_names_the_motion_line(tmp_path):
    path = _bvh(tmp_path, _value(2, 0, "1e300"))
    motion = path.read_text().splitlines().index("MOTION") + 1
    with pytest.raises(BvhError) as caught:
        read_bvh(path)
    assert caught.value.line == motion + 5  # Frames, Frame Time, then motion lines 0, 1, 2


# --- device recordings (with the ground truth) --------------------------------------------------

CLEAN = {
    "rate": 60.0, "jitter_ms": 0.0, "latency_ms": 0.0, "position_noise_mm": 0.0,
    "rotation_noise_deg": 0.0, "dropout_rate": 0.0,
}  # fmt: skip


def _device_file(tmp_path, skeleton, name="dev.npz", seed=0, frames=60, **changes) -> Path:
    body = load_sequence(write_motion(tmp_path / f"body{seed}.npz", frames=frames, seed=seed))
    seq = simulate(body, name, skeleton, DeviceSimConfig(**CLEAN))
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    save_device_sequence(path, seq)
    if changes:
        arrays = {**dict(np.load(path)), **changes}
        np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


def _device_case(tmp_path, skeleton, **changes):
    good = dict(np.load(_device_file(tmp_path, skeleton, name="good.npz")))
    for key, value in list(changes.items()):
        if callable(value):
            changes[key] = value(good[key])
    return _device_file(tmp_path, skeleton, **changes)


def _set(index, value):
    return lambda array: _at(array.shape, index, value, array)


DEVICE_CASES = {
    "head at 1e300": ({"head_position": _set((2, 0), 1e300)}, rf"head_position has 1e\+300 \(first at sample 2\), {INF32}"),
    "head 5 km away": ({"head_position": _set((4, 1), 5000.0)}, r"head_position has magnitude 5e\+03 m, beyond MAX_POSITION_M = 1000 m \(first at sample 4\)"),
    "left NaN in a valid sample": ({"left_position": _set((6, 2), np.nan)}, r"the left device has NaN/Inf in a valid sample \(first at sample 6\)"),
    "string positions": ({"head_position": lambda a: a.astype(str)}, r"head_position has dtype <U32, expected numbers"),
    "string times": ({"right_time": lambda a: a.astype(str)}, r"right_time has dtype <U32, expected numbers"),
    "string orientations": ({"left_orientation": lambda a: a.astype(str)}, r"left_orientation has dtype <U32, expected numbers"),
    "string gt_time": ({"gt_time": lambda a: a.astype(str)}, r"gt_time has dtype <U32, expected numbers"),
    "string valid flags": ({"left_valid": lambda a: a.astype(str)}, r"left_valid has dtype <U5, expected bool"),
    "body trans 1e200": ({"trans": _set((3, 1), 1e200)}, rf"trans has 1e\+200 \(first at frame 3\), {INF32}"),
    "empty gender": ({"gender": np.array([], dtype="<U4")}, r"gender must be one string"),
}  # fmt: skip


@pytest.mark.parametrize("case", DEVICE_CASES)
def test_a_bad_value_in_a_device_file_is_its_own_error(tmp_path, skeleton, case):
    change, message = DEVICE_CASES[case]
    path = _device_case(tmp_path, skeleton, **change)
    _raises(SequenceError, message, load_device_sequence, path)
    reader = DeviceReader(calibration=CalibrationConfig(offsets="sequence"))
    _raises(SequenceError, message, lambda p: reader(p, p.read_bytes(), skeleton, TRACKED), path)


def _features(seq, skeleton):
    return device_features(seq, skeleton, TRACKED, CalibrationConfig(offsets="sequence"))


def test_garbage_where_tracking_was_lost_is_ignored(tmp_path, skeleton):
    """A sample that is not valid may hold anything, 1e300 and NaN included."""
    good = dict(np.load(_device_file(tmp_path, skeleton, name="good.npz")))
    position, valid = good["head_position"].copy(), good["head_valid"].copy()
    position[5], position[9], valid[[5, 9]] = 1e300, np.nan, False
    path = _device_file(tmp_path, skeleton, head_position=position, head_valid=valid)
    features = _features(load_device_sequence(path), skeleton)
    assert all(np.isfinite(v).all() for v in features.arrays().values())
    assert features.tracker_mask[:, 0].min() == 1.0  # a 1/60 s gap is bridged (max_gap 0.05 s)


# --- tracker recordings (no body) ---------------------------------------------------------------


def _recording_file(tmp_path, skeleton, csv=False) -> Path:
    poses, trans = smooth_motion(12)
    recording = recording_from_body(poses, trans, 60.0, skeleton)
    path = tmp_path / ("r.csv" if csv else "r.npz")
    (save_recording_csv if csv else save_recording)(path, recording)
    return path


def _npz_recording(tmp_path, skeleton, **changes) -> Path:
    good = dict(np.load(_recording_file(tmp_path, skeleton)))
    for key, value in changes.items():
        good[key] = value(good[key]) if callable(value) else value
    np.savez(tmp_path / "bad.npz", **{k: v for k, v in good.items() if v is not None})
    return tmp_path / "bad.npz"


RECORDING_CASES = {
    "NaN in a valid sample": ({"left_position": _set((3, 0), np.nan)}, r"the left tracker has NaN/Inf in a valid sample \(first at sample 3\)"),
    "NaN, no valid flags": ({"right_orientation": _set((8, 1), np.nan), "right_valid": None}, r"the right tracker has NaN/Inf in a valid sample \(first at sample 8\)"),
    "head at 1e300": ({"head_position": _set((2, 2), 1e300)}, rf"head_position has 1e\+300 \(first at sample 2\), {INF32}"),
    "head 2 km away": ({"head_position": _set((5, 0), -2000.0)}, r"head_position has magnitude 2e\+03 m, beyond MAX_POSITION_M"),
    "string time": ({"time": lambda a: a.astype(str)}, r"time has dtype <U32, expected numbers"),
}  # fmt: skip


@pytest.mark.parametrize("case", RECORDING_CASES)
def test_a_bad_value_in_a_recording_is_its_own_error(tmp_path, skeleton, case):
    change, message = RECORDING_CASES[case]
    _raises(RecordingError, message, load_recording, _npz_recording(tmp_path, skeleton, **change))


def test_a_csv_recording_with_a_huge_cell(tmp_path, skeleton):
    path = _recording_file(tmp_path, skeleton, csv=True)
    lines = path.read_text().splitlines()
    cells = lines[4].split(",")
    cells[1] = "1e300"  # head_px of the fourth data row (sample 3)
    lines[4] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    _raises(
        RecordingError,
        rf"head_px..pz has 1e\+300 \(first at sample 3\), {INF32}",
        load_recording,
        path,
    )


def test_a_recording_may_hold_nan_where_its_mask_says_lost(tmp_path, skeleton):
    valid = np.ones(12, bool)
    valid[4] = False
    path = _npz_recording(tmp_path, skeleton, left_position=_set((4, 0), np.nan), left_valid=valid)
    poses = load_recording(path).at_fps(TRACKED)
    assert torch.isfinite(poses.position).all() and poses.observed.all()


# --- one file cannot poison a dataset -----------------------------------------------------------

NAMES = {"train": [f"A/s{i}_poses.npz" for i in range(4)], "test": ["A/t0_poses.npz", "A/t1_poses.npz"]}  # fmt: skip


def _splits(root: Path) -> None:
    (root / "splits").mkdir(parents=True, exist_ok=True)
    for split, names in NAMES.items():
        (root / "splits" / f"{split}.txt").write_text("\n".join(names) + "\n")


def _store_is_finite(store) -> None:
    for split in ("train", "test"):
        for key, values in store.split(split).fields.items():
            assert np.isfinite(values).all(), (split, key)


def test_bad_amass_files_are_skipped_and_the_store_stays_finite(tmp_path):
    root = tmp_path / "raw"
    for i, name in enumerate(n for names in NAMES.values() for n in names):
        write_motion(root / name, frames=40, seed=i)
    _splits(root)
    bad = {
        NAMES["train"][1]: ("trans", (3, 1), 1e200),
        NAMES["test"][1]: ("poses", (2, 5), DBL_MAX),
    }
    for name, (key, index, value) in bad.items():
        arrays = dict(np.load(root / name))
        arrays[key] = _at(arrays[key].shape, index, value, arrays[key])
        np.savez(root / name, **arrays)
    data = {"name": "toy", "source": "folder", "root": str(root), "tracked_joints": list(TRACKED)}
    store = prepare(data, tmp_path / "cache", workers=1, progress=False)
    assert store.manifest["counts"] == {"train": 3, "test": 1}
    failures = {f["name"]: (f["file"], f["error"]) for f in store.manifest["failures"]}
    assert failures.keys() == bad.keys()
    assert failures[NAMES["train"][1]] == (
        str(root / NAMES["train"][1]),
        "trans has 1e+200 (first at frame 3), which float32 (the store's dtype) holds as Inf",
    )
    assert "poses has 1.8e+308 (first at frame 2)" in failures[NAMES["test"][1]][1]
    _store_is_finite(store)


def test_bad_device_files_do_not_move_the_offsets_or_poison_the_store(tmp_path, skeleton):
    """data=gorp over 4 training recordings + 2 test ones; then 2 training files are broken (a
    1e300 head, string positions), the fitted offsets and every stored value must not change."""
    root = tmp_path / "gorp"
    for i, name in enumerate(n for names in NAMES.values() for n in names):
        _device_file(tmp_path / "src", skeleton, name=name, seed=i, frames=80)
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes((tmp_path / "src" / name).read_bytes())
    _splits(root)
    data = plain(compose("train", ["data=gorp", f"data.device_dir={root}"]).data)

    def offsets(cache: Path) -> tuple[dict, object]:
        store = prepare(data, cache, workers=1, progress=False)
        (record,) = (cache / "raw").glob("offsets-*.json")
        return json.loads(record.read_text())["offsets"], store

    broken = NAMES["train"][:2]
    clean_offsets, _ = offsets(tmp_path / "clean")
    for name in broken:  # the clean fit without these two: what the poisoned run must give
        (root / name).unlink()
    (root / "splits" / "train.txt").write_text("\n".join(NAMES["train"][2:]) + "\n")
    expected, _ = offsets(tmp_path / "without")
    _splits(root)
    arrays = dict(np.load(tmp_path / "src" / broken[0]))
    arrays["head_position"] = _at(
        arrays["head_position"].shape, (2, 0), 1e300, arrays["head_position"]
    )
    np.savez(root / broken[0], **arrays)
    arrays = dict(np.load(tmp_path / "src" / broken[1]))
    arrays["left_position"] = arrays["left_position"].astype(str)
    np.savez(root / broken[1], **arrays)

    got, store = offsets(tmp_path / "poisoned")
    assert store.manifest["counts"] == {"train": 2, "test": 2}
    problems = {f["name"]: f["error"] for f in store.manifest["failures"]}
    assert problems == {
        broken[0]: "head_position has 1e+300 (first at sample 2), which float32 (the store's dtype) holds as Inf",
        broken[1]: "left_position has dtype <U32, expected numbers",
    }  # fmt: skip
    assert got == expected  # the broken files took no part in the fit
    assert clean_offsets.keys() == got.keys()
    _store_is_finite(store)


# --- the offset fit itself, given poses no loader checked ---------------------------------------


def _fits(seqs, skeleton):
    total = {}
    for seq in seqs:
        for device, fit in fit_offsets(seq, skeleton, TRACKED, CalibrationConfig()).items():
            total.setdefault(device, OffsetFit()).merge(fit)
    return total


def _clean_sequences(tmp_path, skeleton, count=4):
    seqs = []
    for i in range(count):
        body = load_sequence(write_motion(tmp_path / f"m{i}.npz", frames=80, seed=i))
        noisy = {**CLEAN, "position_noise_mm": 2.0, "rotation_noise_deg": 1.0, "seed": i}
        seqs.append(simulate(body, f"A/m{i}.npz", skeleton, DeviceSimConfig(**noisy)))
    return seqs


def _moved(seq, device, shift):
    stream = seq.devices[device]
    moved = replace(stream, position=stream.position + shift)
    return replace(seq, path=f"{seq.path} (moved)", devices={**seq.devices, device: moved})


def test_the_robust_fit_is_the_plain_least_squares_fit_on_clean_data(tmp_path, skeleton):
    """No frame and no recording is left out of clean data: the sums over every frame, exactly."""
    fits = _fits(_clean_sequences(tmp_path, skeleton), skeleton)
    for device, fit in fits.items():
        assert fit.rejected == 0 and not fit.outliers() and len(fit.parts) == 4
        solved = fit.solve()
        np.testing.assert_array_equal(solved.translation, fit.translation_sum / fit.count)
        assert fit.count == sum(p.count for p in fit.parts), device


@pytest.mark.parametrize(
    ("case", "shift"),
    [
        ("a head at 1e300 (past the loader)", 1e300),  # every frame beyond MAX_DEVICE_DISTANCE_M
        ("a head 5 m off (a wrong world)", 5.0),  # likewise
        ("a head 0.6 m off (within the gate)", 0.6),  # an odd recording among four
    ],
)
def test_one_poisoned_recording_does_not_move_the_offset(tmp_path, skeleton, case, shift):
    """Tolerance 1e-12 m / 1e-12: the kept frames are exactly the clean recordings'; only the
    order of the float64 sums may differ (a few ulps of values below 1)."""
    clean = _clean_sequences(tmp_path, skeleton)
    expected = {d: f.solve() for d, f in _fits(clean, skeleton).items()}
    poisoned = _fits([*clean, _moved(clean[0], "head", np.array([shift, 0.0, 0.0]))], skeleton)
    fit = poisoned["head"]  # left and right count the unmoved copy twice: not compared
    got, frames = fit.solve(), fit.parts[-1].count + fit.rejected
    np.testing.assert_allclose(got.translation, expected["head"].translation, atol=1e-12)
    np.testing.assert_allclose(got.rotation, expected["head"].rotation, atol=1e-12)
    beyond = shift > MAX_DEVICE_DISTANCE_M
    assert fit.rejected == (frames if beyond else 0) and frames > 30
    assert [p.source for p, _ in fit.outliers()] == ([] if beyond else [f"{clean[0].path} (moved)"])


def test_a_recording_fitted_alone_whose_device_is_never_on_its_joint(tmp_path, skeleton):
    seq = _moved(_clean_sequences(tmp_path, skeleton, 1)[0], "left", np.array([0.0, 0.0, 1e300]))
    with pytest.raises(
        ValueError,
        match=r"no observed frame .*\(\d+ frames with the device more than MAX_DEVICE_DISTANCE_M = 1 m",
    ):
        _features(seq, skeleton)


# --- a run with non-finite metrics --------------------------------------------------------------


def _result(mpjpe_of_bad: float, total: float) -> EvalResult:
    names = ["A/t0_poses.npz", "A/t1_poses.npz", "A/t2_poses.npz"]
    rows = pd.DataFrame({"name": names, "frames": [10, 12, 9], "mpjpe": [3.0, mpjpe_of_bad, 4.0],
                         "jitter": [1.0, np.nan, 2.0]})  # fmt: skip
    return EvalResult({"mpjpe": total, "jitter": 1.5}, rows, seconds=1.0, frames=31)


def _record(tmp_path, result):
    paths = [f"paths.results_dir={tmp_path / 'results'}", f"paths.output_dir={tmp_path / 'out'}"]
    cfg = compose("train", paths)
    store = SimpleNamespace(path=tmp_path / "store", manifest={
        "protocol": "p", "variant": "v", "counts": {"test": 3}, "frames": {"test": 31},
        "tracked_joints": list(TRACKED),
    })  # fmt: skip
    return cfg, train_record(
        cfg, SimpleNamespace(counted=()), store, "f", {}, result, {"total": 1.0}
    )


def test_a_run_with_a_nan_metric_is_failed_and_names_the_sequence(tmp_path):
    cfg, record = _record(tmp_path, _result(np.nan, np.nan))
    assert record["status"] == "failed"
    assert record["error"] == (
        "test metrics not finite (mpjpe); non-finite values in 1 test sequence(s): "
        "A/t1_poses.npz (mpjpe, jitter)"
    )
    assert record["nonfinite"] == {
        "metrics": ["mpjpe"],
        "sequences": {"A/t1_poses.npz": ["mpjpe", "jitter"]},
    }
    (written,) = load_records(tmp_path / "results" / "runs")
    assert written["status"] == "failed" and written["metrics"]["mpjpe"] is None
    # train.py reports the RunFailed pipeline.run raises through failure_record: no second record
    assert failure_record(cfg, RunFailed(record))["path"] == record["path"]
    assert len(load_records(tmp_path / "results" / "runs")) == 1
    frame = records_frame(load_records(tmp_path / "results" / "runs"))
    assert list(frame["status"]) == ["failed"]  # mmar tables lists it as failed, not in a table


def test_an_inf_metric_fails_too_and_finite_metrics_are_ok(tmp_path):
    _, record = _record(tmp_path / "inf", _result(np.inf, np.inf))
    assert record["status"] == "failed" and "A/t1_poses.npz (mpjpe, jitter)" in record["error"]
    # A sequence too short for jitter scores NaN there (0 / 0), which the total leaves out: ok.
    _, record = _record(tmp_path / "ok", _result(5.0, 4.0))
    assert record["status"] == "ok" and "error" not in record and "nonfinite" not in record


def test_the_pipeline_raises_run_failed_after_writing_the_failed_record(
    tmp_path, skeleton, monkeypatch
):
    """mmar.pipeline.run over a real (small) store, with the training and the evaluation replaced:
    the evaluation's NaN makes the run fail after its record is written, as train.py reports."""
    import mmar.eval.evaluate
    import mmar.pipeline

    root = tmp_path / "gorp"
    for i, name in enumerate(n for names in NAMES.values() for n in names):
        _device_file(root, skeleton, name=name, seed=i, frames=40)
    _splits(root)
    cfg = compose("train", [
        "data=gorp", f"data.device_dir={root}", "prepare.workers=1", "progress=false",
        f"paths.results_dir={tmp_path / 'results'}", f"paths.output_dir={tmp_path / 'out'}",
        f"paths.cache_dir={tmp_path / 'cache'}",
    ])  # fmt: skip
    entry = SimpleNamespace(key="k", path=tmp_path / "stage")
    stage = mmar.pipeline.StageRun(entry, cached=True, seconds=0.0, parameters=1)
    monkeypatch.setattr(mmar.pipeline, "run_stage", lambda *args: stage)
    monkeypatch.setattr(mmar.pipeline, "evaluated_models", lambda *args: (None, None))

    class NaNEvaluator:
        def __init__(self, *args, **kwargs):
            pass

        def evaluate(self, *args, **kwargs):
            return _result(np.nan, np.nan)

    monkeypatch.setattr(mmar.eval.evaluate, "Evaluator", NaNEvaluator)
    with pytest.raises(
        RunFailed, match=r"test metrics not finite \(mpjpe\).*A/t1_poses.npz"
    ) as err:
        mmar.pipeline.run(cfg)
    (written,) = load_records(tmp_path / "results" / "runs")
    assert written["status"] == "failed" and written["id"] == err.value.record["id"]
    assert written["nonfinite"]["sequences"] == {"A/t1_poses.npz": ["mpjpe", "jitter"]}
    assert failure_record(cfg, err.value) is err.value.record  # what train.py does with it
    assert len(load_records(tmp_path / "results" / "runs")) == 1
