"""Training losses shared by the stages (docs/model.md).

Every term is a SmoothL1 (Huber, ``beta = 1``) mean, as in the released training code. Motion
tensors are ``[B, T, 22, C]`` (time on dim 1); tracker features are ``[B, T, J, 18]`` with the world
position of each tracked joint at ``12:15``. Positions are in metres, rotations in 6D.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import roma
import torch
import torch.nn.functional as F
from torch import Tensor

from mmar.body import GROUPS, NUM_JOINTS, Skeleton
from mmar.body.rotations import sixd_to_axis_angle, sixd_to_rotmat, wrap_axis_angle
from mmar.layout import HEAD, POSITION


def smooth_l1(pred: Tensor, target: Tensor) -> Tensor:
    """Mean SmoothL1 with ``beta = 1``: quadratic below 1, linear above."""
    if pred.shape != target.shape:
        raise ValueError(f"loss: prediction {tuple(pred.shape)} != target {tuple(target.shape)}")
    return F.smooth_l1_loss(pred, target, beta=1.0)


def rotation_reconstruction(pred6d: Tensor, gt6d: Tensor, root_weight: float = 1.0) -> Tensor:
    """``root_weight`` x the mean over the root joint + the mean over the other 21 joints.

    ``[..., 22, 6]``. The release down-weights the root (0.2): its global orientation is largely
    given by the head tracker, and a separate mean keeps it from being 1/22 of a joint mean.
    """
    if pred6d.shape[-2] != NUM_JOINTS:
        raise ValueError(
            f"rotation_reconstruction: expected [..., 22, 6], got {tuple(pred6d.shape)}"
        )
    root = smooth_l1(pred6d[..., :1, :], gt6d[..., :1, :])
    return root_weight * root + smooth_l1(pred6d[..., 1:, :], gt6d[..., 1:, :])


def velocity(pred: Tensor, gt: Tensor, stride: int = 1) -> Tensor:
    """SmoothL1 between the frame differences of ``[B, T, ...]`` at ``stride``.

    The frames taken are ``0, stride, 2 stride, ...`` and each term is ``x[(k+1) s] - x[k s]``
    (the release's stride-3 velocity pairs frames 3k+3 and 3k), so the differences do not overlap.
    """
    if stride < 1 or pred.ndim < 2 or pred.shape[1] <= stride:
        raise ValueError(
            f"velocity: need stride >= 1 and more than {stride} frames on dim 1, "
            f"got stride {stride} and shape {tuple(pred.shape)}"
        )
    return smooth_l1(pred[:, ::stride].diff(dim=1), gt[:, ::stride].diff(dim=1))


def root_relative(positions: Tensor) -> Tensor:
    """Joint positions ``[..., 22, 3]`` relative to the root joint."""
    return positions - positions[..., :1, :]


def local_joints(pred_pos: Tensor, gt_pos: Tensor) -> Tensor:
    """SmoothL1 between joint positions ``[..., 22, 3]`` taken relative to each body's root.

    Translation cancels, so the prediction may be posed with zero translation and the ground truth
    in the world.
    """
    return smooth_l1(root_relative(pred_pos), root_relative(gt_pos))


def tracker_rows(tracked_joints: Sequence[int], joints: Sequence[int]) -> list[int]:
    """Where each of ``joints`` sits among the tracker rows (``tracked_joints`` order)."""
    tracked = [int(j) for j in tracked_joints]
    missing = [j for j in joints if j not in tracked]
    if missing:
        raise ValueError(f"tracked joints {tracked} do not include joints {missing}")
    return [tracked.index(j) for j in joints]


def fk_positions(rotmats: Tensor, skeleton: Skeleton) -> Tensor:
    """World joints ``[..., 22, 3]`` of local rotations ``[..., 22, 3, 3]`` at zero translation."""
    return skeleton.forward_kinematics(rotmats, rotmats.new_zeros((*rotmats.shape[:-3], 3)))[1]


def hand_alignment(
    pred_rotmats: Tensor,
    trackers: Tensor,
    skeleton: Skeleton,
    tracked_joints: Sequence[int],
    positions: Tensor | None = None,
) -> Tensor:
    """SmoothL1 between the wrists of the head-aligned prediction and the tracker wrist positions.

    ``pred_rotmats [..., 22, 3, 3]`` are local rotations; ``trackers [..., J, 18+]`` follow
    ``tracked_joints`` ((15, 20, 21) or (0, 15, 20, 21)); device sources append a 19th value, the
    validity mask (a filled frame's position is still the best estimate, so it is used as is).
    A global translation of the prediction has no effect: only where the wrists sit relative to the head counts. A caller that already
    posed ``pred_rotmats`` (FK at any translation) passes those ``positions [..., 22, 3]`` so FK,
    the costliest part of the backward pass for a small model, runs once.
    """
    if trackers.shape[-2] != len(tracked_joints) or trackers.shape[-1] < 18:
        raise ValueError(
            f"hand_alignment: trackers must be [..., {len(tracked_joints)}, 18 or more] for "
            f"tracked joints {list(tracked_joints)}, got {tuple(trackers.shape)}"
        )
    head, *wrists = tracker_rows(tracked_joints, (HEAD, *GROUPS["hands"]))
    tracked = trackers[..., POSITION]
    if positions is None:
        positions = fk_positions(pred_rotmats, skeleton)
    aligned = positions + (tracked[..., head, :] - positions[..., HEAD, :]).unsqueeze(-2)
    return smooth_l1(aligned[..., list(GROUPS["hands"]), :], tracked[..., wrists, :])


# --- the refiner's terms (docs/model.md, MRN) ---------------------------------------------------

# Just under 1: asin's gradient is infinite at 1 (rotations pi apart); the angle so capped is off
# by at most 3e-3 rad, and only there.
_GEODESIC_CLAMP = 1.0 - 1e-6


def wrapped_rotation(pred6d: Tensor, gt6d: Tensor) -> Tensor:
    """MotionMAR's rotation loss: L1 of the axis-angle difference, wrapped through a rotation.

    Both ``[..., 6]`` go to axis-angle (angle in [0, pi]); their component-wise difference, read
    as a rotation vector, is mapped to a rotation matrix and back, which wraps it to angle <= pi
    (the MPJRE convention). Mean absolute value over every joint and component, radians.
    """
    if pred6d.shape != gt6d.shape or pred6d.shape[-1] != 6:
        raise ValueError(
            f"wrapped_rotation: expected two equal [..., 6] shapes, got {tuple(pred6d.shape)} "
            f"and {tuple(gt6d.shape)}"
        )
    diff = sixd_to_axis_angle(gt6d) - sixd_to_axis_angle(pred6d)
    return wrap_axis_angle(diff).abs().mean()


def geodesic_rotation(pred6d: Tensor, gt6d: Tensor) -> Tensor:
    """Mean SO(3) geodesic distance (the relative rotation's angle, radians) of ``[..., 6]``."""
    if pred6d.shape != gt6d.shape or pred6d.shape[-1] != 6:
        raise ValueError(
            f"geodesic_rotation: expected two equal [..., 6] shapes, got {tuple(pred6d.shape)} "
            f"and {tuple(gt6d.shape)}"
        )
    pred, gt = sixd_to_rotmat(pred6d), sixd_to_rotmat(gt6d)
    return roma.rotmat_geodesic_distance(pred, gt, clamping=_GEODESIC_CLAMP).mean()


def velocity_l1(pred: Tensor, gt: Tensor, stride: int = 1) -> Tensor:
    """:func:`velocity` (the same frame pairs) with a plain L1 distance: the paper's ``|| . ||_1``."""
    if stride < 1 or pred.shape != gt.shape or pred.ndim < 2 or pred.shape[1] <= stride:
        raise ValueError(
            f"velocity_l1: need stride >= 1 and equal shapes with more than {stride} frames on "
            f"dim 1, got stride {stride} and shapes {tuple(pred.shape)}, {tuple(gt.shape)}"
        )
    return F.l1_loss(pred[:, ::stride].diff(dim=1), gt[:, ::stride].diff(dim=1))


def joint_distance(pred_pos: Tensor, gt_pos: Tensor) -> Tensor:
    """Mean Euclidean distance between root-relative joints ``[..., 22, 3]`` (metres)."""
    if pred_pos.shape != gt_pos.shape:
        raise ValueError(
            f"joint_distance: prediction {tuple(pred_pos.shape)} != target {tuple(gt_pos.shape)}"
        )
    return (root_relative(pred_pos) - root_relative(gt_pos)).norm(dim=-1).mean()


def head_aligned_joints(
    pred_pos: Tensor,
    gt_pos: Tensor,
    head_position: Tensor,
    joints: Sequence[int] = GROUPS["trackers_3"],
) -> Tensor:
    """SmoothL1 between ``joints`` of two bodies ``[..., 22, 3]``, each first shifted so that its
    head lands on ``head_position [..., 3]`` (the head tracker).

    Only the body's shape relative to its head counts, not where FK happened to place it. The
    head itself then agrees exactly, so with the default joints (15, 20, 21) it adds zeros to the
    mean: the release's term, 2/3 of a wrists-only mean.
    """
    if pred_pos.shape != gt_pos.shape or tuple(head_position.shape) != (*pred_pos.shape[:-2], 3):
        raise ValueError(
            f"head_aligned_joints: bodies {tuple(pred_pos.shape)} and {tuple(gt_pos.shape)} "
            f"must match, and head_position {tuple(head_position.shape)} be their [..., 3]"
        )

    def aligned(positions: Tensor) -> Tensor:
        shift = head_position - positions[..., HEAD, :]
        return positions[..., list(joints), :] + shift.unsqueeze(-2)

    return smooth_l1(aligned(pred_pos), aligned(gt_pos))


def jitter(positions: Tensor) -> Tensor:
    """Mean norm of the third frame difference of root-relative joints ``[B, T, 22, 3]``.

    The Jitter metric of the prediction alone, without its fps^3 factor (a smoothness penalty,
    not a comparison with the ground truth).
    """
    if positions.ndim < 3 or positions.shape[1] < 4:
        raise ValueError(
            f"jitter: need [B, T, ..., 3] with T >= 4 frames, got {tuple(positions.shape)}"
        )
    return root_relative(positions).diff(n=3, dim=1).norm(dim=-1).mean()


def body_terms(
    pred6d: Tensor,
    batch: Mapping[str, Tensor],
    weights: Mapping[str, float],
    skeleton: Skeleton,
    tracked_joints: tuple[int, ...],
) -> dict[str, Tensor]:
    """The unweighted full-body terms with a non-zero weight: 6D reconstruction (the root weighted
    by ``root_weight``), 6D velocity, root-relative FK joints and the head-aligned wrists."""
    targets = batch["targets"]
    terms = {}
    if weights["rec"]:
        terms["rec"] = rotation_reconstruction(pred6d, targets, weights["root_weight"])
    if weights["velocity"]:
        terms["velocity"] = velocity(pred6d, targets)
    if weights["local_joints"] or weights["hands"]:
        with torch.autocast(pred6d.device.type, enabled=False):  # FK in float32
            rotmats = sixd_to_rotmat(pred6d.float())
            positions = fk_positions(rotmats, skeleton)
        if weights["local_joints"]:
            terms["local_joints"] = local_joints(positions, batch["positions"])
        if weights["hands"]:
            terms["hands"] = hand_alignment(
                rotmats, batch["trackers"], skeleton, tracked_joints, positions
            )
    return terms
