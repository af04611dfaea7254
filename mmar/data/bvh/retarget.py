"""A parsed BVH's motion carried onto the 22-joint SMPL skeleton: :func:`retarget`.

:func:`bvh_forward_kinematics` gives the world rotations and positions of every BVH joint. A
joint's local rotation composes its rotation channels in the listed order on column vectors
("Zrotation Yrotation Xrotation" -> Rz @ Ry @ Rx, degrees); a position channel replaces that
component of the joint's OFFSET.

Retargeting. A calibration pose (frame 0, the T-pose added to the CMU clips, or the hierarchy's
zero pose) stands for SMPL's rest pose. The two postures differ: CMU's T-pose arms hang ~8 deg
below SMPL's and its legs, feet and neck sit at other set angles. Copying rotation changes alone
would carry those differences into every frame, so each SMPL joint gets a fixed rest alignment
``C_j`` taking its rest bones onto the calibration pose's corresponding bones (the minimal
rotation for one bone, the best fit for several). With ``G`` global rotations,

    G_smpl_j(t) = G_bvh(t) @ G_bvh(calibration)^T @ C_j

so each SMPL bone points where its source bone points, in every frame (exactly when the source
bone hangs rigidly from the mapped joint), and twists with the source joint. SMPL joints mapped to
``-`` keep their rest rotation relative to their parent. The BVH's Y-up world becomes AMASS's Z-up
one (+90 deg about X, on root orientation and translation), units become metres, and ``trans``
puts the SMPL pelvis on the source root (pelvis = ``J_0 + trans``), which must stay within
:data:`mmar.data.amass.MAX_POSITION_M` (a wrong ``scale`` or a corrupt root fails here, naming the
motion frame). ``floor=True`` then shifts the clip vertically so that its lowest foot joint
(ankles and toes, whole clip) is at z = 0.

A joint map file has one ``<bvh_joint> <smpl_joint>`` pair per line (``#`` starts a comment; ``-``
as the BVH joint keeps that SMPL joint at rest); each of the 22 SMPL joints appears exactly once.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import numpy as np
import roma
import torch

from mmar.body.rotations import axis_angle_to_rotmat, rotmat_to_axis_angle
from mmar.body.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, SMPL_MALE_REST_JOINTS, Skeleton
from mmar.data.amass import ANGLE, POSITION, check_values
from mmar.data.bvh.reader import Bvh, BvhError

CMU_UNIT_M = 0.056444  # metres per unit of the CMU "MotionBuilder-friendly" BVH conversion
CMU_MAP: Mapping[str, str | None] = MappingProxyType(
    {
        "pelvis": "Hips", "left_hip": "LeftUpLeg", "right_hip": "RightUpLeg", "spine1": "Spine",
        "left_knee": "LeftLeg", "right_knee": "RightLeg", "spine2": "Spine1",
        "left_ankle": "LeftFoot", "right_ankle": "RightFoot", "spine3": None,
        "left_foot": "LeftToeBase", "right_foot": "RightToeBase", "neck": "Neck1",
        "left_collar": None, "right_collar": None, "head": "Head", "left_shoulder": "LeftArm",
        "right_shoulder": "RightArm", "left_elbow": "LeftForeArm", "right_elbow": "RightForeArm",
        "left_wrist": "LeftHand", "right_wrist": "RightHand",
    }
)  # fmt: skip
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # +90 deg about X
FEET = tuple(JOINT_INDEX[n] for n in ("left_ankle", "right_ankle", "left_foot", "right_foot"))
_REST = np.asarray(SMPL_MALE_REST_JOINTS)  # the protocol skeleton (docs/conventions.md)


def euler_to_rotmat(axes: str, degrees: np.ndarray) -> np.ndarray:
    """``R = R_axes[0] @ R_axes[1] @ ...`` (intrinsic, column vectors); ``degrees`` ``[F, D]``.

    numpy rather than ``roma.euler_to_rotmat`` (equal, see the tests): ~50x faster on the
    90 000 joint rotations of a 3000-frame clip.
    """
    rotation = np.broadcast_to(np.eye(3), (len(degrees), 3, 3))
    for k, axis in enumerate(axes):
        i = "XYZ".index(axis)
        j, m = (i + 1) % 3, (i + 2) % 3
        cos, sin = np.cos(np.radians(degrees[:, k])), np.sin(np.radians(degrees[:, k]))
        factor = np.zeros((len(degrees), 3, 3))
        factor[:, i, i] = 1.0
        factor[:, j, j], factor[:, j, m], factor[:, m, j], factor[:, m, m] = cos, -sin, sin, cos
        rotation = rotation @ factor
    return rotation


def bvh_forward_kinematics(bvh: Bvh, motion: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """World rotations ``[F, J, 3, 3]`` and positions ``[F, J, 3]`` (file units) of every joint.

    ``motion`` ``[F, C]`` defaults to the file's; zeros give the hierarchy's rest pose.
    """
    values = bvh.motion if motion is None else motion
    columns = np.cumsum([0, *map(len, bvh.channels)])
    rotations: list[np.ndarray] = []
    positions: list[np.ndarray] = []
    for joint, (parent, channels) in enumerate(zip(bvh.parents, bvh.channels, strict=True)):
        own = values[:, columns[joint] : columns[joint + 1]]
        offset = np.repeat(bvh.offsets[joint][None], len(values), axis=0)
        for k, name in enumerate(channels):
            if name.endswith("position"):
                offset[:, "XYZ".index(name[0])] = own[:, k]
        angles = [k for k, name in enumerate(channels) if name.endswith("rotation")]
        local = euler_to_rotmat("".join(channels[k][0] for k in angles), own[:, angles])
        if parent < 0:
            rotations.append(local)
            positions.append(offset)
        else:
            rotations.append(rotations[parent] @ local)
            positions.append(positions[parent] + (rotations[parent] @ offset[..., None])[..., 0])
    return np.stack(rotations, axis=1), np.stack(positions, axis=1)


def _check_map(joint_map: Mapping[str, str | None], where: str | Path) -> None:
    unknown = sorted(set(joint_map) - set(JOINT_NAMES))
    missing = [name for name in JOINT_NAMES if name not in joint_map]
    if unknown or missing:
        problem = f"joint map: unknown SMPL joints {unknown}, SMPL joints not mapped {missing}"
        raise BvhError(where, f"{problem} (each of {list(JOINT_NAMES)} needs a BVH joint or '-')")
    if joint_map["pelvis"] is None:
        raise BvhError(where, "joint map: the pelvis needs a BVH joint (it carries the motion)")


def read_joint_map(path: str | Path) -> dict[str, str | None]:
    """Read a joint map file: ``<bvh_joint> <smpl_joint>`` lines, ``-`` = keep the joint at rest."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise BvhError(path, f"cannot read the joint map ({err})") from err
    joint_map: dict[str, str | None] = {}
    for number, line in enumerate(lines, 1):
        words = line.split("#", 1)[0].split()
        if len(words) not in (0, 2):
            raise BvhError(path, f"expected '<bvh_joint> <smpl_joint>', found {line!r}", number)
        if words and words[1] in joint_map:
            raise BvhError(path, f"SMPL joint {words[1]!r} is mapped twice", number)
        if words:
            joint_map[words[1]] = None if words[0] == "-" else words[0]
    _check_map(joint_map, path)
    return joint_map


def _sources(bvh: Bvh, joint_map: Mapping[str, str | None]) -> list[int | None]:
    """The BVH joint behind each SMPL joint (``None``: kept at rest relative to its parent)."""
    _check_map(joint_map, bvh.path)
    index = {name: i for i, name in enumerate(bvh.names)}
    unmatched = [n for n in JOINT_NAMES if joint_map[n] is not None and joint_map[n] not in index]
    if unmatched:
        absent = sorted({joint_map[n] for n in unmatched})
        problem = f"the skeleton does not fit the joint map: BVH joints {absent} are missing"
        raise BvhError(bvh.path, f"{problem}, so SMPL joints {unmatched} cannot be mapped (--map)")
    return [None if joint_map[n] is None else index[joint_map[n]] for n in JOINT_NAMES]


def _followers(joint: int, sources: list[int | None]) -> list[int]:
    """SMPL joints placed by ``joint``'s rotation alone: the first mapped joint down each branch."""
    found = []
    for child in (c for c, p in enumerate(PARENTS) if p == joint):
        found += [child] if sources[child] is not None else _followers(child, sources)
    return found


def _rest_alignment(rest: np.ndarray, calibration: np.ndarray) -> np.ndarray:
    """``C`` with ``C @ rest_bone ~ calibration_bone`` for ``[K, 3]`` bone vectors (directions)."""
    u, v = (torch.from_numpy(b / np.linalg.norm(b, axis=-1)[:, None]) for b in (rest, calibration))
    if len(u) > 1:
        return roma.rigid_vectors_registration(u, v).numpy()
    if len(u) == 0:
        return np.eye(3)
    # The minimal rotation, so the source joint's twist about the bone carries over unchanged.
    axis = torch.linalg.cross(u[0], v[0])
    sin, cos = axis.norm(), torch.dot(u[0], v[0])
    return axis_angle_to_rotmat(axis / sin.clamp_min(1e-12) * torch.atan2(sin, cos)).numpy()


def _smpl_global(bvh_rot: np.ndarray, calibration: list, sources: list, path: str) -> np.ndarray:
    """SMPL global rotations ``[F, 22, 3, 3]`` from the BVH's ``[F, J, 3, 3]`` (see the top)."""
    calib_rot, calib_pos = calibration
    smpl: list[np.ndarray] = []
    for joint, source in enumerate(sources):
        if source is None:
            smpl.append(smpl[PARENTS[joint]])
            continue
        followers = [f for f in _followers(joint, sources) if sources[f] != source]
        bones = calib_pos[[sources[f] for f in followers]] - calib_pos[source]
        moving = np.linalg.norm(bones, axis=-1) > 1e-9
        align = _rest_alignment((_REST[followers] - _REST[joint])[moving], bones[moving])
        if joint == 0:
            # The pelvis keeps the source root's frame, both being the body frame of an upright
            # T-pose facing +Z: hips and spine sit by different anatomical conventions in the two
            # skeletons, and fitting them would pitch the pelvis (~15 deg for CMU). A large fit
            # means that the calibration pose does not face +Z.
            if np.trace(align) < 1 + 2 * np.cos(np.radians(45)):
                raise BvhError(path, "the calibration pose does not face +Z with +Y up")
            align = np.eye(3)
        smpl.append(bvh_rot[:, source] @ calib_rot[source].T @ align)
    return np.stack(smpl, axis=1)


def retarget(
    bvh: Bvh,
    joint_map: Mapping[str, str | None] = CMU_MAP,
    scale: float = CMU_UNIT_M,
    calibration: int | None = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """SMPL body poses ``[N, 22, 3]`` (axis-angle) and ``trans`` ``[N, 3]`` (m), AMASS's Z-up world.

    ``calibration`` is the frame standing for SMPL's rest pose, left out of the output (CMU: frame
    0, the added T-pose); ``None`` calibrates on the hierarchy's zero pose and keeps every frame.
    ``scale`` is metres per BVH unit.
    """
    sources = _sources(bvh, joint_map)
    rotations, positions = bvh_forward_kinematics(bvh)
    if calibration is None:
        calib = [x[0] for x in bvh_forward_kinematics(bvh, np.zeros_like(bvh.motion[:1]))]
    elif 0 <= calibration < len(bvh.motion) and len(bvh.motion) > 1:
        calib = [rotations[calibration], positions[calibration]]
        rotations, positions = (np.delete(x, calibration, axis=0) for x in (rotations, positions))
    else:
        problem = f"calibration frame {calibration} leaves no motion ({len(bvh.motion)} frames)"
        raise BvhError(bvh.path, problem)
    world = Y_UP_TO_Z_UP @ _smpl_global(rotations, calib, sources, bvh.path)
    parents = world[:, list(PARENTS[1:])]
    local = np.concatenate([world[:, :1], parents.swapaxes(-1, -2) @ world[:, 1:]], axis=1)
    trans = scale * positions[:, sources[0]] @ Y_UP_TO_Z_UP.T - _REST[0]
    poses = rotmat_to_axis_angle(torch.from_numpy(local)).numpy()
    # The message names the BVH's motion frame (the calibration frame is left out of the output).
    frames = np.arange(len(bvh.motion))
    if calibration is not None:
        frames = np.delete(frames, calibration)
    where = (BvhError, frames, "motion frame")
    check_values(bvh.path, "the retargeted poses", poses, ANGLE, *where)
    check_values(bvh.path, f"trans (m, at scale {scale:g} m per unit)", trans, POSITION, *where)
    return poses, trans


def floor_aligned(poses: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """``trans`` shifted vertically so that the lowest foot joint of the clip is at z = 0."""
    local = axis_angle_to_rotmat(torch.from_numpy(poses))
    _, joints = Skeleton.smplh_male().forward_kinematics(local, torch.from_numpy(trans))
    return trans - np.array([0.0, 0.0, float(joints[:, FEET, 2].min())])
