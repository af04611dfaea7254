"""The refiner's loss terms (mmar.losses) on hand-made inputs: zero when equal, known values."""

from __future__ import annotations

import math

import pytest
import torch

from mmar import losses
from mmar.body.rotations import (
    axis_angle_to_6d,
    axis_angle_to_rotmat,
    identity_6d,
    rotmat_to_6d,
    sixd_to_rotmat,
)


def about(axis: str, angles: torch.Tensor) -> torch.Tensor:
    """Rotation vectors of ``angles [...]`` about the x, y or z axis, ``[..., 3]``."""
    aa = torch.zeros(*angles.shape, 3)
    aa[..., "xyz".index(axis)] = angles
    return aa


def test_wrapped_rotation_zero_known_value_and_the_wrap_past_pi():
    gt = axis_angle_to_6d(0.5 * torch.randn(2, 5, 22, 3))
    assert losses.wrapped_rotation(gt, gt.clone()) == 0
    # a rotation of 0.3 rad about x against the identity: |(0.3, 0, 0)| averaged over 3 components
    pred = axis_angle_to_6d(about("x", torch.full((2, 5, 22), 0.3)))
    torch.testing.assert_close(
        losses.wrapped_rotation(pred, identity_6d(2, 5, 22)), torch.tensor(0.1)
    )
    # pi - 0.05 about +z and about -z are 0.1 rad apart; their components differ by 2 pi - 0.1
    near_pi = torch.full((1, 4, 22), math.pi - 0.05)
    pred, gt = axis_angle_to_6d(about("z", -near_pi)), axis_angle_to_6d(about("z", near_pi))
    torch.testing.assert_close(
        losses.wrapped_rotation(pred, gt), torch.tensor(0.1 / 3), atol=1e-4, rtol=0
    )


def test_geodesic_rotation_is_the_angle_between_the_rotations():
    axes = torch.nn.functional.normalize(torch.randn(3, 6, 22, 3), dim=-1)
    angles = torch.rand(3, 6, 22) * 3.0
    gt = axis_angle_to_6d(0.5 * torch.randn(3, 6, 22, 3))
    # R_pred = R_gt R(axis, angle): the relative rotation's angle is `angles`
    pred = rotmat_to_6d(sixd_to_rotmat(gt) @ axis_angle_to_rotmat(axes * angles[..., None]))
    torch.testing.assert_close(losses.geodesic_rotation(pred, gt), angles.mean(), atol=1e-4, rtol=0)
    assert losses.geodesic_rotation(gt, gt.clone()) < 1e-3
    with pytest.raises(ValueError, match="geodesic_rotation"):
        losses.geodesic_rotation(gt, gt[..., :3])


@pytest.mark.parametrize("loss", [losses.wrapped_rotation, losses.geodesic_rotation])
def test_rotation_losses_have_finite_gradients_at_the_target(loss):
    gt = axis_angle_to_6d(0.5 * torch.randn(2, 4, 22, 3))
    pred = gt.clone().requires_grad_()
    loss(pred, gt).backward()
    assert torch.isfinite(pred.grad).all()


def test_velocity_l1_is_the_mean_absolute_difference_of_the_same_frame_pairs():
    gt = torch.randn(2, 7, 22, 6)
    ramp = 0.2 * torch.arange(7.0)[None, :, None, None]
    assert losses.velocity_l1(gt + 1.0, gt) < 1e-6
    torch.testing.assert_close(losses.velocity_l1(gt + ramp, gt), torch.tensor(0.2))
    pred = gt.clone()
    pred[:, [1, 2, 4, 5]] += 1.0  # stride 3 pairs frames (3, 0) and (6, 3) only
    assert losses.velocity_l1(pred, gt, stride=3) == 0 and losses.velocity_l1(pred, gt) > 0
    with pytest.raises(ValueError, match="velocity_l1"):
        losses.velocity_l1(pred, gt, stride=7)


def test_joint_distance_is_root_relative_and_euclidean():
    gt = torch.randn(2, 3, 22, 3)
    assert losses.joint_distance(gt + torch.tensor([1.0, -2.0, 0.5]), gt) < 1e-6
    pred = gt.clone()
    pred[..., 7, :] += torch.tensor([0.3, 0.4, 0.0])  # 0.5 m off at one of 22 joints
    torch.testing.assert_close(losses.joint_distance(pred, gt), torch.tensor(0.5 / 22))


def test_head_aligned_joints_place_both_heads_on_the_tracker():
    gt = torch.randn(2, 3, 22, 3)
    head = torch.randn(2, 3, 3)
    assert losses.head_aligned_joints(gt + 5.0, gt, head) < 1e-10  # a global shift is free
    pred = gt.clone()
    pred[..., 20, 0] += 0.3  # the left wrist 0.3 m off in x: one of 3 joints x 3 coordinates
    torch.testing.assert_close(
        losses.head_aligned_joints(pred, gt, head), torch.tensor(0.5 * 0.3**2 / 9)
    )
    pred = gt.clone()
    pred[..., 15, :] += 2.0  # moving the head moves the whole aligned body the other way
    torch.testing.assert_close(
        losses.head_aligned_joints(pred, gt, head), torch.tensor(1.5 * 6 / 9)
    )
    with pytest.raises(ValueError, match="head_aligned_joints"):
        losses.head_aligned_joints(pred, gt, head[..., :2])


def test_jitter_is_the_mean_third_difference_of_root_relative_joints():
    t = torch.arange(6.0)
    positions = torch.zeros(1, 6, 22, 3)
    positions[..., 0] = 0.7 * t[None, :, None]  # the whole body at constant velocity
    assert losses.jitter(positions) < 1e-6
    positions[0, :, 9, 1] += t**3  # one joint on a cubic: third difference 6 everywhere
    torch.testing.assert_close(losses.jitter(positions), torch.tensor(6.0 / 22))
    positions[0, :, 0, 2] += (
        t**3
    )  # the root on a cubic in z: every other joint jerks relative to it
    expected = (20 * 6.0 + 6.0 * math.sqrt(2)) / 22  # joint 9 now (0, 6, -6), the root itself 0
    torch.testing.assert_close(losses.jitter(positions), torch.tensor(expected))
    with pytest.raises(ValueError, match="T >= 4"):
        losses.jitter(positions[:, :3])
