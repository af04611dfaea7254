"""The body of a synthetic take: joint rotations from its control channels.

Targets are set in the *heading frame* (the body frame turned only by the walking direction) and
turned into local rotations through the parent chain, so arms hang with gravity when the torso
bends, the gaze stays level while walking and feet stay flat whatever the legs do. Axes and the
mirroring of the right side are those of :mod:`mmar.data.synthetic_legs`; the left arm hangs by
``R_z`` negative, its elbow flexes by ``R_y`` negative.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mmar.body.rotations import axis_angle_to_rotmat, rotmat_to_axis_angle
from mmar.body.skeleton import NUM_JOINTS, Skeleton
from mmar.data.synthetic_legs import Gait, chain, mirror, pose_legs, rot
from mmar.data.synthetic_motions import Style


def _fraction(rotmat: Tensor, fraction: float) -> Tensor:
    """``R^fraction``: the same axis, a fraction of the angle (splits a turn over neck and head)."""
    return axis_angle_to_rotmat(fraction * rotmat_to_axis_angle(rotmat))


def arm_rotations(flex, abd, twist, elbow, frames: int) -> tuple[Tensor, Tensor]:
    """Left upper arm (heading frame) and elbow; see ``synthetic_motions.arm_angles``."""
    upper = chain(frames, (0, -flex), (2, abd - np.pi / 2), (0, twist))
    return upper, rot(1, -elbow, frames)


def _upper_body(local: Tensor, c: dict, style: Style, gait: Gait, pelvis: Tensor, fps) -> None:
    """Spine, head (gaze held in the heading frame) and arms (directions in the heading frame)."""
    n, crouch = len(gait.speed), np.clip(c["crouch"], 0.0, 1.0)
    bend = style.spine_lean + c["bend"] + 0.35 * crouch + 0.05 * gait.speed
    # Shoulders counter-rotate the pelvis and stay level over its roll.
    spine = chain(n, (0, bend / 3), (2, -0.04 * gait.sway / 3), (1, -1.5 * gait.yaw / 3))
    local[:, 3] = local[:, 6] = local[:, 9] = spine
    torso = pelvis @ spine @ spine @ spine
    gaze = chain(n, (1, c["look_yaw"]), (0, style.head_pitch + c["look_pitch"]))
    neck = _fraction(torso.transpose(1, 2) @ gaze, 0.5)
    local[:, 12], local[:, 15] = neck, (torso @ neck).transpose(1, 2) @ gaze

    swing = style.arm_swing * gait.weight * (0.15 + 0.2 * gait.speed)
    swing = swing * np.cos(2 * np.pi * gait.cycles)
    clap = c["clap"] * np.sin(np.pi * np.cumsum(c["clap_hz"]) / fps) ** 2  # opens from closed
    wave = np.sin(2 * np.pi * np.cumsum(c["wave_hz"]) / fps)
    for side, sign, (collar, shoulder, elbow) in (("l", -1, (13, 16, 18)), ("r", 1, (14, 17, 19))):
        flex = c[f"{side}_flex"] + sign * swing  # each arm swings with the opposite leg
        upper, forearm = arm_rotations(
            flex, c[f"{side}_abd"] + clap, c[f"{side}_twist"] + c[f"{side}_wave"] * wave,
            np.maximum(c[f"{side}_elbow"] + gait.weight * (0.1 + 0.15 * gait.speed), 0.0), n,
        )  # fmt: skip
        girdle = rot(2, 0.25 * np.clip((flex - 1.2) / 1.5, 0.0, 1.0), n)  # shrug for raised arms
        if side == "r":
            upper, forearm, girdle = mirror(upper), mirror(forearm), mirror(girdle)
        local[:, collar], local[:, elbow] = girdle, forearm
        local[:, shoulder] = (torso @ girdle).transpose(1, 2) @ upper


def pose_take(
    c: dict[str, np.ndarray], style: Style, skeleton: Skeleton, fps: float, rng: np.random.Generator
) -> Tensor:
    """Local rotations ``[N, 22, 3, 3]`` (joint 0 in the Z-up world) from the control channels."""
    n, gait = len(c["t"]), Gait.from_controls(c, style, fps, rng)
    heading = rng.uniform(0.0, 2.0 * np.pi) + np.cumsum(gait.turn) / fps
    sway_hz, sway_phase = rng.uniform(0.15, 0.35), rng.uniform(0.0, 2.0 * np.pi)
    weight_shift = c["shift"] * np.sin(2 * np.pi * sway_hz * c["t"] + sway_phase)
    lean = 0.04 * gait.speed + 0.45 * np.clip(c["crouch"], 0.0, 1.0)
    pelvis = chain(n, (1, gait.yaw), (0, lean), (2, 0.05 * gait.sway))  # in the heading frame
    local = torch.eye(3, dtype=torch.float64).repeat(n, NUM_JOINTS, 1, 1)
    local[:, 0] = chain(n, (2, heading), (0, np.pi / 2)) @ pelvis  # Y-up body into the Z-up world
    pose_legs(local, skeleton, c, style, gait, pelvis, 0.025 * gait.sway + weight_shift, fps)
    _upper_body(local, c, style, gait, pelvis, fps)
    return local
