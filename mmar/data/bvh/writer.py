"""AMASS-format motion -> BVH on the 22-joint SMPL skeleton: :func:`write_bvh`.

The file is laid out so that ``mmar import-bvh --smpl`` (:data:`SMPL_MAP`, :data:`SMPL_UNIT_M`,
calibration on the hierarchy's zero pose) gives the motion back unchanged; the importer poses the
protocol skeleton, so a file written with another ``skeleton`` comes back retargeted onto it:

- The hierarchy is the skeleton's rest pose in centimetres. SMPL's body frame already is the
  importer's BVH world (+Y up, facing +Z), so the rest joints go in as they are: the zero pose is
  the rest pose, every rest alignment of :func:`~mmar.data.bvh.retarget.retarget` is the identity
  and each joint's channels are its SMPL local rotation.
- Only the root sees AMASS's Z-up world. The importer turns the BVH world into it with
  ``Y_UP_TO_Z_UP``, so the root rotation and position are taken back through its transpose; the
  root's position channels (which replace its OFFSET) hold the pelvis, ``J_0 + trans``.
- Rotation channels are ``Zrotation Yrotation Xrotation`` (``Rz @ Ry @ Rx``, the importer's
  :func:`~mmar.data.bvh.retarget.euler_to_rotmat`) in degrees. Six decimals (~2e-8 rad, 1e-8 m)
  keep the round trip far inside 1e-4 rad. At gimbal lock (Y = +-90 deg) the angles are not
  unique, but any decomposition composes back to the same rotation.

Frame 0 is motion frame 0: no calibration T-pose is added, the zero pose stands for it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import numpy as np
import roma
import torch

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.body.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, Skeleton
from mmar.data.bvh.retarget import Y_UP_TO_Z_UP
from mmar.utils import atomic_write

SMPL_UNIT_M = 0.01  # metres per unit of the BVH files written here (centimetres)
SMPL_MAP: Mapping[str, str | None] = MappingProxyType({name: name for name in JOINT_NAMES})
_ROTATION = "Zrotation Yrotation Xrotation"
# End Sites continue a leaf's bone by half its length (a hand, a toe, a head): viewers draw a
# bone to them, the importer ignores them.
_END_SITE = 0.5


def _hierarchy(rest: np.ndarray) -> tuple[list[str], list[int]]:
    """HIERARCHY lines for ``rest`` joints ``[22, 3]`` (file units) and the joints in file order."""
    lines, order = ["HIERARCHY"], []

    def joint(j: int, pad: str) -> None:
        order.append(j)
        bone = rest[j] - rest[PARENTS[j]] if j else rest[0]
        kind, channels = ("JOINT", "3") if j else ("ROOT", "6 Xposition Yposition Zposition")
        lines.extend([f"{pad}{kind} {JOINT_NAMES[j]}", pad + "{", f"{pad}\tOFFSET {_xyz(bone)}"])
        lines.append(f"{pad}\tCHANNELS {channels} {_ROTATION}")
        children = [c for c, p in enumerate(PARENTS) if p == j]
        for child in children:
            joint(child, pad + "\t")
        if not children:
            end = f"{pad}\t\tOFFSET {_xyz(_END_SITE * bone)}"
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", end, f"{pad}\t}}"])
        lines.append(pad + "}")

    joint(0, "")
    return lines, order


def _xyz(vector: np.ndarray) -> str:
    return " ".join(f"{v:.6f}" for v in vector)


def _checked(
    path: Path, poses: np.ndarray, trans: np.ndarray, fps: float
) -> tuple[np.ndarray, ...]:
    """Body poses ``[N, 22, 3]`` and ``trans`` ``[N, 3]`` (float64); bad ones: ValueError."""
    poses, trans = np.asarray(poses, dtype=np.float64), np.asarray(trans, dtype=np.float64)
    if poses.ndim == 3 and poses.shape[1:] == (NUM_JOINTS, 3):
        body = poses
    elif poses.ndim == 2 and poses.shape[1] in (3 * NUM_JOINTS, 156):
        body = poses[:, : 3 * NUM_JOINTS].reshape(-1, NUM_JOINTS, 3)
    else:
        shapes = "[N, 22, 3], [N, 66] or [N, 156]"
        raise ValueError(f"{path}: poses must be {shapes}, got {poses.shape}")
    if len(body) == 0:
        raise ValueError(f"{path}: poses has no frames")
    expected = (len(body), 3)
    if trans.shape != expected:
        raise ValueError(f"{path}: trans must be {expected} to match poses, got {trans.shape}")
    for name, values in (("poses", body), ("trans", trans)):
        if not np.isfinite(values).all():
            frame = int(np.argwhere(~np.isfinite(values))[0, 0])
            raise ValueError(f"{path}: {name} has NaN/Inf (first at frame {frame})")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"{path}: fps must be positive and finite, got {fps}")
    return body, trans


def write_bvh(
    path: str | Path,
    poses: np.ndarray,
    trans: np.ndarray,
    fps: float,
    skeleton: Skeleton | None = None,
) -> Path:
    """Write AMASS-format motion as a BVH file at ``path`` (atomic) and return ``path``.

    ``poses`` ``[N, 22, 3]``, ``[N, 66]`` or ``[N, 156]`` (body part used) are axis-angle local
    rotations, joint 0 the root orientation in AMASS's Z-up world; ``trans`` ``[N, 3]`` metres
    (pelvis = ``J_0 + trans``). ``skeleton`` (default: the protocol's SMPL-H male) gives the
    hierarchy's bones; with the default, ``mmar import-bvh --smpl`` reproduces the motion.
    """
    path = Path(path)
    body, trans = _checked(path, poses, trans, fps)
    rest = (skeleton or Skeleton.smplh_male()).rest_joints.numpy()
    lines, order = _hierarchy(rest / SMPL_UNIT_M)
    local = axis_angle_to_rotmat(torch.from_numpy(body))
    local[:, 0] = torch.from_numpy(Y_UP_TO_Z_UP.T) @ local[:, 0]
    degrees = roma.rotmat_to_euler("ZYX", local[:, order], degrees=True).numpy()
    # The importer's trans = scale * root @ Y_UP_TO_Z_UP^T - J_0, solved for the root position.
    root = (trans + rest[0]) @ Y_UP_TO_Z_UP / SMPL_UNIT_M
    motion = np.concatenate([root, degrees.reshape(len(body), -1)], axis=1)
    with atomic_write(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as handle:
        handle.write("\n".join([*lines, "MOTION", f"Frames: {len(motion)}", ""]))
        handle.write(f"Frame Time: {1 / fps:.10g}\n")
        np.savetxt(handle, motion, fmt="%.6f")
    return path
