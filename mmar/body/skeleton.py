"""The 22-joint SMPL body skeleton, its named joint groups and batched forward kinematics.

Every protocol in this field (AvatarPoser, AGRoL, SAGE, MotionMAR) poses all sequences with one
fixed rest skeleton, the male SMPL-H model with zero betas (docs/conventions.md), so ground truth is FK of
that skeleton. The built-in rest joints below are ``J_regressor @ v_template`` of the SMPL male model
(``../shared/reference/skeleton.md``; four public sources agree, and its pelvis equals SMPL-H male's
to 4e-8 m). With the user's ``smplh/male/model.npz`` use :func:`mmar.data.body_model.skeleton_from_model_file` instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import torch
from torch import Tensor

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)  # fmt: skip
PARENTS: tuple[int, ...] = (
    -1,
    0,
    0,
    0,
    1,
    2,
    3,
    4,
    5,
    6,
    7,
    8,
    9,
    9,
    9,
    12,
    13,
    14,
    16,
    17,
    18,
    19,
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX: Mapping[str, int] = MappingProxyType({n: i for i, n in enumerate(JOINT_NAMES)})

# Named index sets; the metric joint sets (docs/conventions.md) and the tracker sets come from here.
GROUPS: Mapping[str, tuple[int, ...]] = MappingProxyType(
    {
        "all": tuple(range(NUM_JOINTS)),
        "root": (0,),
        "body": tuple(range(1, NUM_JOINTS)),  # the 21 joints of the AGRoL MPJRE (root excluded)
        "hands": (20, 21),
        "upper": (3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21),
        "lower": (0, 1, 2, 4, 5, 7, 8, 10, 11),
        "head": (15,),
        "trackers_3": (15, 20, 21),  # S1 / S3: head and both wrists
        "trackers_4": (0, 15, 20, 21),  # S2: the pelvis first
    }
)

# SMPL male, zero betas, zero pose; metres in the body frame (Y-up, +Z forward, +X subject's left).
# Source: ../shared/reference/skeleton.md (J_regressor @ v_template of the SMPL male model).
SMPL_MALE_REST_JOINTS: tuple[tuple[float, float, float], ...] = (
    (-0.00217368, -0.24078917, 0.02858379),
    (0.05640767, -0.32306921, 0.01091971),
    (-0.06248341, -0.33130245, 0.01504126),
    (0.00226577, -0.11638562, -0.00980143),
    (0.09985910, -0.70953867, 0.01895671),
    (-0.10574003, -0.71499033, 0.01019822),
    (0.00675421, 0.02157077, 0.01701890),
    (0.08506877, -1.13641306, -0.01847128),
    (-0.08668449, -1.13503592, -0.02436345),
    (0.00448962, 0.07760317, 0.01987394),
    (0.12612313, -1.19669901, 0.10357114),
    (-0.12152436, -1.19714148, 0.10595984),
    (-0.00890056, 0.28923869, -0.01359363),
    (0.07619210, 0.19160286, 0.00097577),
    (-0.07846403, 0.19007550, -0.00383344),
    (0.00121265, 0.37817605, 0.03681623),
    (0.19911348, 0.23680795, -0.01807023),
    (-0.19169234, 0.23692877, -0.01230551),
    (0.45444538, 0.22115892, -0.04101671),
    (-0.45181985, 0.22255948, -0.04357424),
    (0.72015463, 0.23385703, -0.04839145),
    (-0.72092823, 0.22935320, -0.04960101),
)


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A rest pose of the 22 SMPL body joints and the kinematic tree over it.

    ``rest_joints`` is ``[22, 3]`` float64, metres, in the body model's own frame.
    """

    rest_joints: Tensor
    source: str = "builtin:smpl_male"

    def __post_init__(self) -> None:
        if tuple(self.rest_joints.shape) != (NUM_JOINTS, 3):
            raise ValueError(f"rest joints must be [22, 3], got {tuple(self.rest_joints.shape)}")
        if not torch.isfinite(self.rest_joints).all():
            raise ValueError(f"rest joints from {self.source} contain NaN or Inf")
        object.__setattr__(self, "rest_joints", self.rest_joints.to(torch.float64))

    @classmethod
    def smplh_male(cls) -> Skeleton:
        """The protocol skeleton: SMPL(-H) male, zero betas (the built-in table)."""
        return cls(torch.tensor(SMPL_MALE_REST_JOINTS, dtype=torch.float64))

    @property
    def parents(self) -> tuple[int, ...]:
        return PARENTS

    @property
    def offsets(self) -> Tensor:
        """Bone vectors ``J_j - J_parent(j)`` ``[22, 3]``; the root's entry is ``J_0`` itself."""
        parents = torch.tensor((0, *PARENTS[1:]))
        offsets = self.rest_joints - self.rest_joints[parents]
        offsets[0] = self.rest_joints[0]
        return offsets

    @property
    def bone_lengths(self) -> Tensor:
        """Length of the bone from each joint's parent to it ``[21]`` (joints 1..21)."""
        return self.offsets[1:].norm(dim=-1)

    def fingerprint(self) -> list[list[float]]:
        """The rest joints as plain lists (for manifests and stage hashes)."""
        return [[round(float(v), 9) for v in joint] for joint in self.rest_joints]

    def forward_kinematics(self, local_rotmats: Tensor, trans: Tensor) -> tuple[Tensor, Tensor]:
        """Pose the skeleton.

        ``local_rotmats`` ``[..., 22, 3, 3]`` (joint 0 = global root orientation), ``trans`` ``[..., 3]``.
        Returns ``(global_rotmats [..., 22, 3, 3], positions [..., 22, 3])`` in the world frame, with the
        AMASS convention: root position = ``J_0 + trans``, the root offset is *not* rotated.
        """
        if local_rotmats.shape[-3:] != (NUM_JOINTS, 3, 3):
            raise ValueError(
                f"local_rotmats must be [..., 22, 3, 3], got {tuple(local_rotmats.shape)}"
            )
        offsets = self.offsets.to(local_rotmats).unsqueeze(-1).unbind(0)
        # One split instead of 22 strided views: it halves the backward pass of the FK losses.
        local = local_rotmats.unbind(-3)
        global_rot = [local[0]]
        positions = [offsets[0].squeeze(-1) + trans.to(local_rotmats)]
        for j in range(1, NUM_JOINTS):
            p = PARENTS[j]
            global_rot.append(global_rot[p] @ local[j])
            positions.append(positions[p] + (global_rot[p] @ offsets[j]).squeeze(-1))
        return torch.stack(global_rot, dim=-3), torch.stack(positions, dim=-2)
