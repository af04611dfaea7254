import json

import numpy as np
import pytest
import torch

from mmar.body import GROUPS, JOINT_NAMES, PARENTS, Skeleton
from mmar.body.rotations import axis_angle_to_rotmat
from mmar.data.body_model import ModelFileError, skeleton_from_model_file


def fk_by_homogeneous_transforms(
    rest: np.ndarray, local: np.ndarray, trans: np.ndarray
) -> np.ndarray:
    """An independent FK: per frame, per joint, chains of 4x4 transforms [R_j | J_j - J_parent]."""
    positions = np.zeros((len(local), 22, 3))
    for t in range(len(local)):
        world = [None] * 22
        for j in range(22):
            m = np.eye(4)
            m[:3, :3] = local[t, j]
            if PARENTS[j] < 0:
                m[:3, 3] = rest[0] + trans[t]  # AMASS: the root offset is not rotated
                world[j] = m
            else:
                m[:3, 3] = rest[j] - rest[PARENTS[j]]
                world[j] = world[PARENTS[j]] @ m
            positions[t, j] = world[j][:3, 3]
    return positions


def test_tree_and_groups():
    assert len(JOINT_NAMES) == len(PARENTS) == 22
    assert all(p < j for j, p in enumerate(PARENTS)), "parents precede children"
    assert set(GROUPS["upper"]) | set(GROUPS["lower"]) == set(range(22))
    assert not set(GROUPS["upper"]) & set(GROUPS["lower"])
    assert GROUPS["trackers_3"] == (15, 20, 21) and GROUPS["trackers_4"] == (0, 15, 20, 21)
    assert JOINT_NAMES[15] == "head" and JOINT_NAMES[20] == "left_wrist"


def test_builtin_rest_joints_match_reference(reference_dir):
    ref = json.loads((reference_dir / "skeleton_smpl_male.json").read_text())
    skeleton = Skeleton.smplh_male()
    assert list(ref["names"]) == list(JOINT_NAMES)
    assert list(ref["parents"]) == list(PARENTS)
    joints = np.asarray(ref["rest_joints"])
    np.testing.assert_allclose(skeleton.rest_joints.numpy(), joints, atol=1e-8)


def test_fk_matches_independent_loop(skeleton):
    torch.manual_seed(1)
    aa = torch.randn(7, 22, 3, dtype=torch.float64)
    trans = torch.randn(7, 3, dtype=torch.float64)
    local = axis_angle_to_rotmat(aa)
    global_rot, positions = skeleton.forward_kinematics(local, trans)
    expected = fk_by_homogeneous_transforms(
        skeleton.rest_joints.numpy(), local.numpy(), trans.numpy()
    )
    np.testing.assert_allclose(positions.numpy(), expected, atol=1e-12)
    # global rotation of a joint = product of local rotations along its chain
    chain = local[:, 0] @ local[:, 3] @ local[:, 6] @ local[:, 9] @ local[:, 12] @ local[:, 15]
    torch.testing.assert_close(global_rot[:, 15], chain)


def test_fk_any_leading_shape_and_rest_pose(skeleton):
    local = torch.eye(3, dtype=torch.float64).expand(2, 3, 22, 3, 3)
    trans = torch.zeros(2, 3, 3, dtype=torch.float64)
    trans[..., 2] = 1.0
    _, positions = skeleton.forward_kinematics(local, trans)
    assert positions.shape == (2, 3, 22, 3)
    torch.testing.assert_close(positions[1, 2], skeleton.rest_joints + trans[0, 0])


def test_fk_root_offset_not_rotated(skeleton):
    """Rotating the root moves children about J_0 + trans, and the root itself stays put."""
    local = torch.eye(3, dtype=torch.float64).repeat(1, 22, 1, 1)
    local[:, 0] = axis_angle_to_rotmat(torch.tensor([[0.0, 0.0, np.pi / 2]], dtype=torch.float64))
    _, positions = skeleton.forward_kinematics(local, torch.zeros(1, 3, dtype=torch.float64))
    torch.testing.assert_close(positions[0, 0], skeleton.rest_joints[0])
    bone = skeleton.rest_joints[3] - skeleton.rest_joints[0]
    torch.testing.assert_close(positions[0, 3] - positions[0, 0], local[0, 0] @ bone)


def test_bone_lengths_are_preserved_by_fk(skeleton):
    local = axis_angle_to_rotmat(torch.randn(5, 22, 3, dtype=torch.float64))
    _, positions = skeleton.forward_kinematics(local, torch.randn(5, 3, dtype=torch.float64))
    lengths = (positions[:, 1:] - positions[:, list(PARENTS[1:])]).norm(dim=-1)
    torch.testing.assert_close(lengths, skeleton.bone_lengths.expand(5, 21))


def test_rejects_bad_shapes(skeleton):
    with pytest.raises(ValueError, match="22, 3, 3"):
        skeleton.forward_kinematics(torch.zeros(4, 21, 3, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="22, 3"):
        Skeleton(torch.zeros(21, 3))


def write_model(path, rng, vertices=60, with_tree=True):
    v_template = rng.normal(size=(vertices, 3))
    regressor = rng.random((52, vertices))
    regressor /= regressor.sum(1, keepdims=True)
    shapedirs = rng.normal(size=(vertices, 3, 16)) * 0.01
    arrays = {"v_template": v_template, "J_regressor": regressor, "shapedirs": shapedirs}
    if with_tree:
        parents = np.array([2**32 - 1, *PARENTS[1:], *range(20, 50)], dtype=np.uint32)[:52]
        arrays["kintree_table"] = np.stack([parents, np.arange(52, dtype=np.uint32)])
    np.savez(path, **arrays)
    return arrays


def test_model_file_rest_joints_and_fk(tmp_path):
    rng = np.random.default_rng(0)
    arrays = write_model(tmp_path / "model.npz", rng)
    betas = rng.normal(size=10)
    skeleton = skeleton_from_model_file(tmp_path / "model.npz", betas=torch.tensor(betas))
    vertices = arrays["v_template"] + arrays["shapedirs"][..., :10] @ betas
    expected = arrays["J_regressor"][:22] @ vertices
    np.testing.assert_allclose(skeleton.rest_joints.numpy(), expected, atol=1e-12)
    zero = skeleton_from_model_file(tmp_path / "model.npz")
    np.testing.assert_allclose(
        zero.rest_joints.numpy(), arrays["J_regressor"][:22] @ arrays["v_template"]
    )
    local = torch.eye(3, dtype=torch.float64).repeat(2, 22, 1, 1)
    _, positions = skeleton.forward_kinematics(local, torch.ones(2, 3, dtype=torch.float64))
    np.testing.assert_allclose(positions[1].numpy(), expected + 1.0, atol=1e-12)


def test_model_file_matches_reference_model(reference_dir, tmp_path):
    """The reference SMPL-H-format model file agrees with the built-in table to ~1 cm (other model)."""
    ref = np.load(reference_dir / "feature_reference.npz", allow_pickle=False)
    (tmp_path / "model.npz").write_bytes(ref["model_npz_bytes"].tobytes())
    skeleton = skeleton_from_model_file(tmp_path / "model.npz")
    assert skeleton.source == "model:model.npz"
    assert (skeleton.rest_joints - Skeleton.smplh_male().rest_joints).norm(dim=-1).max() < 0.05


@pytest.mark.parametrize(
    "content, message",
    [
        (b"not a zip", "not an .npz archive"),
        ("missing", "missing key 'J_regressor'"),
        ("pickled", "pickled"),
        ("tree", "not the SMPL body tree"),
    ],
)
def test_model_file_errors(tmp_path, content, message):
    path = tmp_path / "model.npz"
    if content == "missing":
        np.savez(path, v_template=np.zeros((5, 3)))
    elif content == "pickled":
        np.savez(path, v_template=np.array([{"a": 1}], dtype=object), J_regressor=np.zeros((52, 5)))
    elif content == "tree":
        arrays = write_model(path, np.random.default_rng(0))
        arrays["kintree_table"][0, 5] = 3
        np.savez(path, **arrays)
    else:
        path.write_bytes(content)
    with pytest.raises(ModelFileError, match=message) as err:
        skeleton_from_model_file(path)
    assert str(path) in str(err.value)
