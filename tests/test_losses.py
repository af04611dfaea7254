"""The shared losses on hand-made inputs: zero when equal, known values for known offsets."""

from __future__ import annotations

import pytest
import torch

from mmar import losses
from mmar.body.rotations import axis_angle_to_rotmat

# SmoothL1 (beta 1) of an offset d: 0.5 d^2 below 1, |d| - 0.5 above.
SMALL, SMALL_LOSS = 0.5, 0.125
LARGE, LARGE_LOSS = 3.0, 2.5


def motion(batch: int = 2, frames: int = 8, channels: int = 6) -> torch.Tensor:
    return torch.randn(batch, frames, 22, channels)


@pytest.mark.parametrize(("offset", "value"), [(SMALL, SMALL_LOSS), (LARGE, LARGE_LOSS)])
@pytest.mark.parametrize("root_weight", [0.2, 1.0])
def test_rotation_reconstruction_of_a_uniform_offset(offset, value, root_weight):
    gt = motion()
    assert losses.rotation_reconstruction(gt, gt.clone(), root_weight) == 0
    got = losses.rotation_reconstruction(gt + offset, gt, root_weight)
    torch.testing.assert_close(got, torch.tensor((root_weight + 1) * value))


def test_rotation_reconstruction_weights_the_root_apart_from_the_other_joints():
    gt = motion()
    root_off, joint_off = gt.clone(), gt.clone()
    root_off[..., 0, :] += SMALL
    joint_off[..., 7, :] += SMALL
    # The root is a mean of its own; one of the other 21 joints is 1/21 of theirs.
    torch.testing.assert_close(
        losses.rotation_reconstruction(root_off, gt, 0.2), torch.tensor(0.2 * SMALL_LOSS)
    )
    torch.testing.assert_close(
        losses.rotation_reconstruction(joint_off, gt, 0.2), torch.tensor(SMALL_LOSS / 21)
    )


def test_velocity_sees_changes_over_time_only():
    gt = motion()
    assert losses.velocity(gt + 5.0, gt) < 1e-10  # a constant offset has no velocity
    ramp = SMALL * torch.arange(8.0)[None, :, None, None]
    torch.testing.assert_close(losses.velocity(gt + ramp, gt), torch.tensor(SMALL_LOSS))
    # stride 3 pairs frames (0, 3) and (3, 6): the ramp moves 3 x 0.5 = 1.5 between them
    torch.testing.assert_close(losses.velocity(gt + ramp, gt, stride=3), torch.tensor(1.0))


def test_velocity_at_stride_three_skips_the_frames_between():
    gt = motion(frames=7)
    pred = gt.clone()
    pred[:, [1, 2, 4, 5]] += 1.0
    assert losses.velocity(pred, gt, stride=3) == 0
    assert losses.velocity(pred, gt, stride=1) > 0
    with pytest.raises(ValueError, match="stride"):
        losses.velocity(pred, gt, stride=7)


def test_local_joints_ignore_translation_and_see_one_joint():
    gt = motion(channels=3)
    assert losses.local_joints(gt + torch.tensor([1.0, -2.0, 3.0]), gt) < 1e-10
    pred = gt.clone()
    pred[..., 9, 0] += SMALL
    torch.testing.assert_close(losses.local_joints(pred, gt), torch.tensor(SMALL_LOSS / 66))
    moved_root = gt.clone()
    moved_root[..., 0, :] += SMALL  # every other joint moves by -0.5 relative to it
    torch.testing.assert_close(
        losses.local_joints(moved_root, gt), torch.tensor(21 * SMALL_LOSS / 22)
    )


def posed(skeleton, tracked=(15, 20, 21), frames: int = 4):
    """Random local rotations and trackers observing their FK at a random world translation."""
    rotmats = axis_angle_to_rotmat(0.4 * torch.randn(2, frames, 22, 3))
    trans = torch.randn(2, frames, 3)
    positions = skeleton.forward_kinematics(rotmats, trans)[1]
    trackers = torch.randn(2, frames, len(tracked), 18)
    trackers[..., 12:15] = positions[..., list(tracked), :]
    return rotmats, trackers


@pytest.mark.parametrize("tracked", [(15, 20, 21), (0, 15, 20, 21)])
def test_hand_alignment_is_zero_for_the_pose_the_trackers_observe(skeleton, tracked):
    rotmats, trackers = posed(skeleton, tracked)
    # the prediction has no translation of its own: placing its head on the tracker is enough
    assert losses.hand_alignment(rotmats, trackers, skeleton, tracked) < 1e-10


def test_hand_alignment_is_invariant_to_a_global_translation(skeleton):
    _, trackers = posed(skeleton)
    other = axis_angle_to_rotmat(0.4 * torch.randn(2, 4, 22, 3))
    before = losses.hand_alignment(other, trackers, skeleton, (15, 20, 21))
    trackers[..., 12:15] += torch.tensor([4.0, -1.0, 0.5])
    after = losses.hand_alignment(other, trackers, skeleton, (15, 20, 21))
    assert before > 0.01
    torch.testing.assert_close(after, before)


def test_hand_alignment_takes_positions_posed_at_any_translation(skeleton):
    _, trackers = posed(skeleton)
    other = axis_angle_to_rotmat(0.4 * torch.randn(2, 4, 22, 3))
    positions = skeleton.forward_kinematics(other, torch.randn(2, 4, 3))[1]
    torch.testing.assert_close(
        losses.hand_alignment(other, trackers, skeleton, (15, 20, 21), positions),
        losses.hand_alignment(other, trackers, skeleton, (15, 20, 21)),
    )


def test_hand_alignment_of_a_known_wrist_offset(skeleton):
    rotmats, trackers = posed(skeleton)
    trackers[..., 1, 12] += SMALL  # the left wrist tracker, x: 1 of the 6 wrist coordinates
    got = losses.hand_alignment(rotmats, trackers, skeleton, (15, 20, 21))
    torch.testing.assert_close(got, torch.tensor(SMALL_LOSS / 6), atol=1e-6, rtol=1e-5)
    head_moved = trackers.clone()
    head_moved[..., 0, 12:15] += 1.0  # the body follows the head: both wrists are now off
    assert losses.hand_alignment(rotmats, head_moved, skeleton, (15, 20, 21)) > got


def test_hand_alignment_reads_the_s2_layout(skeleton):
    rotmats, s2 = posed(skeleton, (0, 15, 20, 21))
    s2[..., 2, 13] -= LARGE
    s1 = s2[..., 1:, :]
    s2[..., 0, 12:15] = 100.0  # the pelvis row must play no part
    expected = losses.hand_alignment(rotmats, s1, skeleton, (15, 20, 21))
    torch.testing.assert_close(expected, torch.tensor(LARGE_LOSS / 6), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        losses.hand_alignment(rotmats, s2, skeleton, (0, 15, 20, 21)), expected
    )


def test_hand_alignment_rejects_a_layout_without_head_or_wrists(skeleton):
    rotmats, trackers = posed(skeleton)
    with pytest.raises(ValueError, match=r"do not include joints \[21\]"):
        losses.hand_alignment(rotmats, trackers, skeleton, (15, 20, 19))
    with pytest.raises(ValueError, match="trackers must be"):
        losses.hand_alignment(rotmats, trackers, skeleton, (0, 15, 20, 21))
