import numpy as np
import pytest

from mmar.data.amass import SequenceError, frame_stride, load_sequence, save_sequence
from tests.data.helpers import smooth_motion, write_motion


def test_round_trip_and_stride(tmp_path):
    path = write_motion(tmp_path / "a_poses.npz", frames=41, fps=120.0)
    seq = load_sequence(path)
    assert seq.poses.shape == (41, 22, 3) and seq.gender == "male" and seq.source_fps == 120.0
    strided = seq.at_60fps()
    assert strided.stride == 2 and len(strided.poses) == 21 and strided.source_fps == 120.0
    np.testing.assert_array_equal(strided.poses, seq.poses[::2])


@pytest.mark.parametrize(
    "fps, stride", [(120.00004577, 2), (60.0, 1), (59.94, 1), (100.0, 2), (250.0, 4)]
)
def test_frame_stride(fps, stride):
    assert frame_stride(fps) == stride


def test_smplx_layout_and_bytes_gender(tmp_path):
    poses, trans = smooth_motion(10)
    full = np.zeros((10, 165))
    full[:, :66] = poses
    path = tmp_path / "x_stageii.npz"
    np.savez(
        path, poses=full, trans=trans, mocap_frame_rate=np.float64(60.0), gender=np.array(b"female")
    )
    seq = load_sequence(path)
    assert seq.gender == "female" and seq.source_fps == 60.0
    np.testing.assert_allclose(seq.poses.reshape(10, 66), poses)


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


GOOD = {
    "poses": np.zeros((10, 156)),
    "trans": np.zeros((10, 3)),
    "mocap_framerate": np.float64(60.0),
}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"poses": None}, "missing key 'poses'"),
        ({"mocap_framerate": None}, "missing frame rate"),
        ({"poses": np.zeros((10, 72))}, r"poses must be \(N, 156\)"),
        ({"trans": np.zeros((9, 3))}, r"trans must be \(10, 3\)"),
        ({"mocap_framerate": np.float64(0.0)}, "frame rate 0.0 Hz"),
        ({"mocap_framerate": np.float64(1e5)}, "frame rate 100000.0 Hz"),
        ({"mocap_framerate": np.float64(np.nan)}, "frame rate nan"),
        ({"poses": np.full((10, 156), np.nan)}, "poses has NaN/Inf"),
        (
            {"trans": np.r_[np.zeros((4, 3)), [[0, np.inf, 0]], np.zeros((5, 3))]},
            "first at frame 4",
        ),
        ({"poses": np.zeros((1, 156)), "trans": np.zeros((1, 3))}, "too few frames"),
        ({"poses": np.zeros((10, 156), dtype=np.int64)}, "expected floats"),
    ],
)
def test_bad_input_names_file_and_problem(tmp_path, change, message):
    arrays = {**GOOD, **change}
    path = _write(tmp_path / "bad_poses.npz", **{k: v for k, v in arrays.items() if v is not None})
    with pytest.raises(SequenceError, match=message) as err:
        load_sequence(path)
    assert str(err.value).startswith(str(path))


def test_shape_file_is_not_a_motion(tmp_path):
    path = _write(tmp_path / "shape.npz", betas=np.zeros(16), gender=np.array("male"))
    with pytest.raises(SequenceError, match="body-shape file"):
        load_sequence(path)


def test_truncated_and_foreign_files(tmp_path):
    good = write_motion(tmp_path / "good_poses.npz")
    truncated = tmp_path / "truncated_poses.npz"
    truncated.write_bytes(good.read_bytes()[:700])
    with pytest.raises(SequenceError, match="truncated or corrupt"):
        load_sequence(truncated)
    text = tmp_path / "text_poses.npz"
    text.write_text("hello")
    with pytest.raises(SequenceError, match=r"not an \.npz archive"):
        load_sequence(text)
    with pytest.raises(SequenceError, match="no such file"):
        load_sequence(tmp_path / "missing.npz")
    pickled = tmp_path / "pickled_poses.npz"
    np.savez(pickled, **GOOD, gender=np.array([{"x": 1}], dtype=object))
    with pytest.raises(SequenceError, match="pickled"):
        load_sequence(pickled)


def test_save_sequence_is_atomic(tmp_path, monkeypatch):
    path = write_motion(tmp_path / "kept_poses.npz")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(RuntimeError):
        save_sequence(path, np.zeros((5, 66)), np.zeros((5, 3)), 60.0)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept_poses.npz"]
