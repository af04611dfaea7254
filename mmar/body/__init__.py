"""The SMPL body: the 22-joint skeleton, its forward kinematics and rotation conventions."""

from mmar.body.skeleton import GROUPS, JOINT_NAMES, NUM_JOINTS, PARENTS, Skeleton

__all__ = ["GROUPS", "JOINT_NAMES", "NUM_JOINTS", "PARENTS", "Skeleton"]
