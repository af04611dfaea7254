"""Per-sequence features, exactly as the published recipe (docs/conventions.md).

From local axis-angle poses and root translation at 60 fps: FK of the protocol skeleton gives global
rotations and world positions; frame 0 is dropped everywhere because it has no velocity.

- ``targets`` ``[T-1, 22, 6]``: local rotations in 6D (joint 0 is the global root orientation);
- ``trackers`` ``[T-1, J, 18]``: per tracked joint ``[global rot 6D, R_{t-1}^T R_t in 6D, world
  position, p_t - p_{t-1}]`` (a per-frame difference, not multiplied by fps);
- ``positions`` ``[T-1, 22, 3]`` world joints, ``head`` ``[T-1, 4, 4]`` the head's world transform,
  ``aa`` ``[T-1, 22, 3]`` the stored axis-angle (kept raw: the AGRoL MPJRE wraps it component-wise).

Device-tracked sequences (:mod:`mmar.data.device`) add ``tracker_mask`` ``[T-1, J]``: 1 where the
tracker was observed, 0 where it was filled in (held or interpolated).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor

from mmar.body.rotations import axis_angle_to_rotmat, relative_rotation, rotmat_to_6d
from mmar.body.skeleton import Skeleton
from mmar.layout import HEAD


@dataclass
class MotionFeatures:
    """The per-frame arrays of one sequence (float32 numpy, same length ``T``).

    ``tracker_mask`` is present only for device-tracked sequences; :meth:`field_names` lists the
    fields every sequence has, :meth:`arrays` also holds the mask when there is one.
    """

    targets: np.ndarray
    trackers: np.ndarray
    positions: np.ndarray
    head: np.ndarray
    aa: np.ndarray
    tracker_mask: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.targets)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls) if f.name != "tracker_mask")

    def arrays(self) -> dict[str, np.ndarray]:
        out = {name: getattr(self, name) for name in self.field_names()}
        if self.tracker_mask is not None:
            out["tracker_mask"] = self.tracker_mask
        return out


def tracker_features(global_rot: Tensor, positions: Tensor) -> Tensor:
    """18-D features of each joint given its world rotations ``[T, J, 3, 3]`` and positions ``[T, J, 3]``.

    Returns ``[T-1, J, 18]``; frame 0 only serves as the previous frame of frame 1.
    """
    rot_velocity = relative_rotation(global_rot[:-1], global_rot[1:])
    return torch.cat(
        [
            rotmat_to_6d(global_rot[1:]),
            rotmat_to_6d(rot_velocity),
            positions[1:],
            positions[1:] - positions[:-1],
        ],
        dim=-1,
    )


def head_transform(global_rot: Tensor, positions: Tensor) -> Tensor:
    """``[..., 4, 4]`` world transform of the head from all-joint rotations and positions."""
    transform = torch.zeros(*positions.shape[:-2], 4, 4, dtype=positions.dtype)
    transform[..., :3, :3] = global_rot[..., HEAD, :, :]
    transform[..., :3, 3] = positions[..., HEAD, :]
    transform[..., 3, 3] = 1.0
    return transform


def compute_features(
    poses: np.ndarray, trans: np.ndarray, skeleton: Skeleton, tracked_joints: tuple[int, ...]
) -> MotionFeatures:
    """Features of one sequence already at 60 fps: ``poses`` ``[T, 22, 3]`` axis-angle, ``trans`` ``[T, 3]``."""
    aa = torch.from_numpy(np.ascontiguousarray(poses, dtype=np.float64))
    local = axis_angle_to_rotmat(aa)
    global_rot, positions = skeleton.forward_kinematics(local, torch.from_numpy(trans).to(aa))
    joints = list(tracked_joints)
    out = MotionFeatures(
        targets=rotmat_to_6d(local[1:]).numpy(),
        trackers=tracker_features(global_rot[:, joints], positions[:, joints]).numpy(),
        positions=positions[1:].numpy(),
        head=head_transform(global_rot[1:], positions[1:]).numpy(),
        aa=aa[1:].numpy(),
    )
    for name in out.field_names():
        setattr(out, name, getattr(out, name).astype(np.float32))
    return out
