"""Rotation conversions, backed by roma, in the convention of AvatarPoser / AGRoL / MotionMAR.

The 6D representation is the first two **columns** of the rotation matrix, column after column:
``[R00, R10, R20, R01, R11, R21]`` (docs/conventions.md). pytorch3d's 6D takes rows instead; mixing the two
silently transposes every rotation, so everything in mmar goes through these functions.
"""

from __future__ import annotations

import roma
import torch
from torch import Tensor


def axis_angle_to_rotmat(aa: Tensor) -> Tensor:
    """Axis-angle (rotation vector, radians) ``[..., 3]`` -> rotation matrix ``[..., 3, 3]``."""
    return roma.rotvec_to_rotmat(aa)


def rotmat_to_axis_angle(rotmat: Tensor) -> Tensor:
    """Rotation matrix ``[..., 3, 3]`` -> axis-angle ``[..., 3]`` with the angle in ``[0, pi]``."""
    return roma.rotmat_to_rotvec(rotmat)


def rotmat_to_6d(rotmat: Tensor) -> Tensor:
    """Rotation matrix ``[..., 3, 3]`` -> 6D ``[..., 6]``: column 0 then column 1."""
    return rotmat[..., :, :2].transpose(-1, -2).reshape(*rotmat.shape[:-2], 6)


def sixd_to_rotmat(sixd: Tensor) -> Tensor:
    """6D ``[..., 6]`` -> rotation matrix ``[..., 3, 3]`` by Gram-Schmidt.

    b1 = normalise(a1); b2 = normalise(a2 - <b1, a2> b1); b3 = b1 x b2, placed as columns. Inputs need
    not be orthonormal (network outputs never are).
    """
    columns = sixd.reshape(*sixd.shape[:-1], 2, 3).transpose(-1, -2)
    return roma.special_gramschmidt(columns)


def axis_angle_to_6d(aa: Tensor) -> Tensor:
    return rotmat_to_6d(axis_angle_to_rotmat(aa))


def sixd_to_axis_angle(sixd: Tensor) -> Tensor:
    return rotmat_to_axis_angle(sixd_to_rotmat(sixd))


def wrap_axis_angle(aa: Tensor) -> Tensor:
    """Map any rotation vector to the equivalent one with angle in ``[0, pi]`` (through R)."""
    return rotmat_to_axis_angle(axis_angle_to_rotmat(aa))


def relative_rotation(previous: Tensor, current: Tensor) -> Tensor:
    """``previous^T @ current``: the rotation that takes ``previous`` to ``current`` in its frame."""
    return previous.transpose(-1, -2) @ current


def identity_6d(*shape: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """The identity rotation in 6D, broadcast to ``[*shape, 6]``."""
    eye = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=dtype)
    return eye.expand(*shape, 6).clone()
