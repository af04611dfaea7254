"""BVH export: :func:`write_bvh` files re-import (``mmar import-bvh --smpl``) as the same motion,
within 1e-4 rad and 1e-6 m, for synthetic and CMU motion, at gimbal lock and near pi; bad input
is refused by name."""

from __future__ import annotations

import math

import numpy as np
import pytest
import roma
import torch

from mmar.body.skeleton import JOINT_NAMES, PARENTS, SMPL_MALE_REST_JOINTS
from mmar.data.amass import load_sequence
from mmar.data.bvh import (
    SMPL_MAP,
    SMPL_UNIT_M,
    Y_UP_TO_Z_UP,
    bvh_forward_kinematics,
    cli,
    read_bvh,
    retarget,
    write_bvh,
)
from mmar.data.synthetic import synthesize_take
from mmar.data.synthetic_motions import Segment, Style

RAD, METRE = 1e-4, 1e-6  # the round trip's tolerances


def _rotmats(poses: np.ndarray) -> torch.Tensor:
    return roma.rotvec_to_rotmat(torch.from_numpy(np.asarray(poses)[:, :66].reshape(-1, 22, 3)))


def _errors(poses, trans, back_poses, back_trans) -> tuple[float, float]:
    """Largest geodesic angle (rad, any joint and frame) and translation difference (m)."""
    angles = roma.rotmat_geodesic_distance(_rotmats(poses), _rotmats(back_poses))
    return float(angles.max()), float(np.abs(np.asarray(back_trans) - trans).max())


def _round_trip(tmp_path, poses, trans, fps=120.0) -> tuple[float, float]:
    path = write_bvh(tmp_path / "take.bvh", poses, trans, fps)
    return _errors(poses, trans, *retarget(read_bvh(path), SMPL_MAP, SMPL_UNIT_M, None))


@pytest.fixture(scope="module")
def take() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return synthesize_take(rng, Style.sample(rng), (Segment("walk", 0.0, 3.0),), 120.0)


def test_synthetic_take_round_trip(tmp_path, take):
    poses, trans = take
    assert poses.shape[1] == 156
    rad, metre = _round_trip(tmp_path, poses, trans)
    assert rad < RAD and metre < METRE


def test_synthetic_take_round_trip_through_the_cli(tmp_path, take):
    poses, trans = take
    path = write_bvh(tmp_path / "take.bvh", poses, trans, 120.0)
    assert cli([str(path), "--out", str(tmp_path / "out"), "--smpl"]) == 0
    sequence = load_sequence(tmp_path / "out" / "take_poses.npz")
    assert sequence.source_fps == 120.0 and len(sequence.poses) == len(poses)  # no frame dropped
    rad, metre = _errors(poses, trans, sequence.poses, sequence.trans)
    assert rad < RAD and metre < METRE


def test_cmu_clip_round_trip(tmp_path, cmu_dir):
    source = read_bvh(cmu_dir / "16_27.bvh")
    poses, trans = retarget(source)
    rad, metre = _round_trip(tmp_path, poses, trans, source.fps)
    assert rad < RAD and metre < METRE


def test_gimbal_lock_and_angles_near_pi_survive(tmp_path):
    rng = np.random.default_rng(3)
    frames = 6
    local = roma.random_rotmat((frames, 22), dtype=torch.float64)
    y_up = torch.from_numpy(Y_UP_TO_Z_UP)
    for frame, y in enumerate((90.0, -90.0, 90.0 - 1e-7, 89.99)):
        # The root's BVH channels are taken after Y_UP_TO_Z_UP^T, so this gives them Y = y.
        zyx = torch.tensor([rng.uniform(-180, 180), y, rng.uniform(-180, 180)], dtype=torch.float64)
        local[frame, 0] = y_up @ roma.euler_to_rotmat("ZYX", zyx, degrees=True)
        local[frame, 5] = roma.euler_to_rotmat("ZYX", zyx, degrees=True)  # a joint at gimbal lock
    axes = torch.nn.functional.normalize(torch.randn(frames, 3, dtype=torch.float64), dim=-1)
    for joint, angle in ((4, math.radians(179)), (18, math.pi - 1e-9), (19, math.pi)):
        local[:, joint] = roma.rotvec_to_rotmat(angle * axes)
    poses = roma.rotmat_to_rotvec(local).numpy()
    trans = rng.normal(0.0, 2.0, (frames, 3))
    rad, metre = _round_trip(tmp_path, poses, trans)
    assert rad < RAD and metre < METRE


def test_header_is_the_smpl_rest_skeleton(tmp_path, take):
    poses, trans = take
    path = write_bvh(tmp_path / "take.bvh", poses[:5], trans[:5], 30.0)
    bvh = read_bvh(path)
    assert sorted(bvh.names) == sorted(JOINT_NAMES) and len(bvh.names) == 22
    parents = [bvh.names[p] if p >= 0 else None for p in bvh.parents]
    assert parents == [JOINT_NAMES[PARENTS[JOINT_NAMES.index(n)]] if n != "pelvis" else None
                       for n in bvh.names]  # fmt: skip
    assert bvh.frame_time == pytest.approx(1 / 30, rel=1e-9) and bvh.fps == 30.0
    rotation = ("Zrotation", "Yrotation", "Xrotation")
    assert bvh.channels[0] == ("Xposition", "Yposition", "Zposition", *rotation)
    assert all(channels == rotation for channels in bvh.channels[1:])
    # The zero pose is SMPL's rest pose, in centimetres, the pelvis at the origin.
    _, zero = bvh_forward_kinematics(bvh, np.zeros_like(bvh.motion[:1]))
    rest = np.asarray(SMPL_MALE_REST_JOINTS)[[JOINT_NAMES.index(n) for n in bvh.names]]
    np.testing.assert_allclose(zero[0] * SMPL_UNIT_M, rest - rest[0], atol=1e-9)


GOOD_POSES, GOOD_TRANS = np.zeros((4, 22, 3)), np.zeros((4, 3))


def _nan(array: np.ndarray, index: tuple) -> np.ndarray:
    array = array.copy()
    array[index] = np.nan
    return array


@pytest.mark.parametrize(
    ("poses", "trans", "fps", "words"),
    [
        (np.zeros((4, 21, 3)), GOOD_TRANS, 30.0, "poses must be [N, 22, 3], [N, 66] or [N, 156]"),
        (np.zeros((4, 65)), GOOD_TRANS, 30.0, "got (4, 65)"),
        (np.zeros((0, 66)), np.zeros((0, 3)), 30.0, "poses has no frames"),
        (GOOD_POSES, np.zeros((3, 3)), 30.0, "trans must be (4, 3) to match poses, got (3, 3)"),
        (_nan(GOOD_POSES, (2, 7, 1)), GOOD_TRANS, 30.0, "poses has NaN/Inf (first at frame 2)"),
        (GOOD_POSES, _nan(GOOD_TRANS, (1, 0)), 30.0, "trans has NaN/Inf (first at frame 1)"),
        (GOOD_POSES, GOOD_TRANS, 0.0, "fps must be positive and finite, got 0.0"),
    ],
)
def test_bad_input_is_refused_by_name(tmp_path, poses, trans, fps, words):
    path = tmp_path / "bad.bvh"
    with pytest.raises(ValueError) as caught:
        write_bvh(path, poses, trans, fps)
    assert str(caught.value).startswith(f"{path}: ") and words in str(caught.value)
    assert list(tmp_path.iterdir()) == []  # nothing written, not even a temporary file
