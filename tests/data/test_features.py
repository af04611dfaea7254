import numpy as np
import torch

from mmar.body.rotations import identity_6d
from mmar.data.amass import frame_stride
from mmar.data.body_model import skeleton_from_model_file
from mmar.data.features import compute_features


def test_hand_built_sequence(skeleton):
    """Still body, constant rotations: rot velocity is the identity, position deltas are zero."""
    frames = 6
    poses = np.zeros((frames, 22, 3))
    poses[:, 0] = [np.pi / 2, 0, 0]
    poses[:, 18] = [0, 0.7, 0]  # a bent elbow, constant
    trans = np.tile([0.3, -0.2, 0.9], (frames, 1))
    trans[3:, 0] += 0.05  # the body steps once between frames 2 and 3
    f = compute_features(poses, trans, skeleton, (15, 20, 21))
    assert f.targets.shape == (5, 22, 6) and f.trackers.shape == (5, 3, 18)
    assert (
        f.positions.shape == (5, 22, 3) and f.head.shape == (5, 4, 4) and f.aa.shape == (5, 22, 3)
    )
    np.testing.assert_allclose(f.trackers[..., 6:12], identity_6d(5, 3).numpy(), atol=1e-7)
    deltas = f.trackers[..., 15:]
    np.testing.assert_allclose(deltas[[0, 1, 3, 4]], 0.0, atol=1e-7)
    np.testing.assert_allclose(deltas[2], np.tile([0.05, 0, 0], (3, 1)), atol=1e-6)
    np.testing.assert_allclose(f.trackers[:, :, 12:15], f.positions[:, [15, 20, 21]], atol=1e-7)
    np.testing.assert_allclose(f.head[:, :3, 3], f.positions[:, 15], atol=1e-7)
    np.testing.assert_allclose(f.aa, poses[1:], atol=1e-7)


def test_s2_tracks_the_pelvis_first(skeleton):
    poses = np.random.default_rng(0).normal(size=(4, 22, 3)) * 0.2
    f = compute_features(poses, np.zeros((4, 3)), skeleton, (0, 15, 20, 21))
    assert f.trackers.shape == (3, 4, 18)
    np.testing.assert_allclose(f.trackers[:, 0, 12:15], f.positions[:, 0], atol=1e-7)


def test_matches_official_recipe(reference_dir, tmp_path):
    ref = np.load(reference_dir / "feature_reference.npz", allow_pickle=False)
    (tmp_path / "model.npz").write_bytes(ref["model_npz_bytes"].tobytes())
    skeleton = skeleton_from_model_file(tmp_path / "model.npz")
    for case in ("case0", "case1"):
        stride = frame_stride(float(ref[f"{case}_mocap_framerate"]))
        poses = ref[f"{case}_poses"][::stride, :66].reshape(-1, 22, 3)
        f = compute_features(poses, ref[f"{case}_trans"][::stride], skeleton, tuple(range(22)))
        # float32 reference vs our float64 computation: agree to ~1e-5 (reference README)
        np.testing.assert_allclose(f.targets, ref[f"{case}_target_6d"], atol=2e-5)
        np.testing.assert_allclose(f.trackers, ref[f"{case}_joint_features"], atol=2e-5)
        np.testing.assert_allclose(f.positions, ref[f"{case}_positions"], atol=2e-5)
        np.testing.assert_allclose(f.head, ref[f"{case}_head_transform"], atol=2e-5)


def test_targets_are_local_6d(skeleton):
    poses = np.random.default_rng(1).normal(size=(3, 22, 3))
    f = compute_features(poses, np.zeros((3, 3)), skeleton, (15,))
    from mmar.body.rotations import axis_angle_to_6d

    np.testing.assert_allclose(
        f.targets, axis_angle_to_6d(torch.from_numpy(poses[1:])).numpy(), atol=1e-6
    )
