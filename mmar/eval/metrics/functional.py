"""The published evaluation metrics (docs/conventions.md), one sequence at a time.

A sequence is ``pred_positions, gt_positions [T, 22, 3]`` (world joint positions, metres) and
``pred_aa, gt_aa [T, 22, 3]`` (local axis-angle rotations, joint 0 = global root orientation). Each
metric is the mean of a set of error terms in its published unit: deg, cm, cm/s, and jitter in m/s^3
with coefficient 1, exactly as the reference code prints it (the paper's tables divide it by 100).

Two MPJRE conventions coexist and differ sharply when a rotation near pi is expressed on either side
of it. MotionMAR reads the component-wise difference ``gt - pred`` of all 22 joints as a rotation
vector and maps it through a rotation matrix and back, which wraps its angle into [0, pi]. AGRoL
takes the 21 body joints (root excluded) and shifts each component by 2 pi into [-pi, pi].

The reference implementation's Rodrigues formula divides the axis by ``theta + 1e-6``, so its
matrices are slightly off SO(3); with exact conversions (roma) MPJRE differs from it by about 1e-5
in relative terms (2e-5 deg on ``metric_reference.npz``), far below any reported precision. Every other
metric agrees with the reference to float32 rounding.

Every metric is a :class:`Definition`; call it like a function. A term of MPJVE reaches one frame
back and a jitter term three (``Definition.context``), which is what the streaming metrics in
:mod:`mmar.eval.metrics` need to score a sequence that arrives in chunks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import torch
from torch import Tensor

from mmar.body import GROUPS, NUM_JOINTS
from mmar.body.rotations import wrap_axis_angle

DEGREES = 180.0 / math.pi
CENTIMETRES = 100.0


class Motion(NamedTuple):
    """A predicted and a ground-truth sequence, every field ``[T, 22, 3]``."""

    pred_positions: Tensor
    gt_positions: Tensor
    pred_aa: Tensor
    gt_aa: Tensor

    @classmethod
    def of(cls, *tensors: Tensor) -> Motion:
        """Validated: four tensors of shape ``[T, 22, 3]`` with the same ``T``."""
        motion = cls(*tensors)
        frames = None
        for name, value in motion._asdict().items():
            shape = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
            if not isinstance(value, Tensor) or value.ndim != 3 or shape[1:] != (NUM_JOINTS, 3):
                raise ValueError(f"{name} must be a tensor [T, {NUM_JOINTS}, 3], got {shape}")
            if frames is not None and len(value) != frames:
                raise ValueError(f"{name} has {len(value)} frames, pred_positions has {frames}")
            frames = len(value)
        return motion


@dataclass(frozen=True)
class Definition:
    """A published metric: the mean of ``errors(motion, fps)`` over one sequence, in ``unit``.

    ``context`` is how many earlier frames each term reaches back to (1 for velocities, 3 for
    jerk): a sequence of T frames has ``T - context`` terms per joint.
    """

    name: str
    unit: str
    errors: Callable[[Motion, float], Tensor]
    context: int = 0

    def __call__(
        self,
        pred_positions: Tensor,
        gt_positions: Tensor,
        pred_aa: Tensor,
        gt_aa: Tensor,
        fps: float = 60,
    ) -> Tensor:
        motion = Motion.of(pred_positions, gt_positions, pred_aa, gt_aa)
        if len(motion.pred_positions) <= self.context:
            raise ValueError(
                f"{self.name} needs at least {self.context + 1} frames, "
                f"got {len(motion.pred_positions)}"
            )
        return self.errors(motion, fps).mean()


def _wrapped_rotation_errors(motion: Motion, fps: float, joints: str) -> Tensor:
    """MotionMAR: ``gt - pred`` as a rotation vector, wrapped through a rotation matrix."""
    diff = (motion.gt_aa - motion.pred_aa)[:, GROUPS[joints]]
    return wrap_axis_angle(diff).abs() * DEGREES


def _shifted_rotation_errors(motion: Motion, fps: float, joints: str) -> Tensor:
    """AGRoL: each component of ``gt - pred`` shifted once by 2 pi when beyond +-pi."""
    diff = (motion.gt_aa - motion.pred_aa)[:, GROUPS[joints]]
    diff = torch.where(diff > math.pi, diff - 2 * math.pi, diff)
    diff = torch.where(diff < -math.pi, diff + 2 * math.pi, diff)
    return diff.abs() * DEGREES


def _position_errors(motion: Motion, fps: float, joints: str) -> Tensor:
    diff = (motion.pred_positions - motion.gt_positions)[:, GROUPS[joints]]
    return diff.norm(dim=-1) * CENTIMETRES


def _velocity_errors(motion: Motion, fps: float) -> Tensor:
    pred_velocity = fps * motion.pred_positions.diff(dim=0)
    gt_velocity = fps * motion.gt_positions.diff(dim=0)
    return (pred_velocity - gt_velocity).norm(dim=-1) * CENTIMETRES


def _jerk_magnitudes(motion: Motion, fps: float, of: str) -> Tensor:
    """``|| fps^3 (x[t+3] - 3 x[t+2] + 3 x[t+1] - x[t]) ||`` of ``{of}_positions``."""
    positions = getattr(motion, f"{of}_positions")
    return (fps**3 * positions.diff(n=3, dim=0)).norm(dim=-1)


mpjre = Definition("mpjre", "deg", partial(_wrapped_rotation_errors, joints="all"))
mpjre_body = Definition("mpjre_body", "deg", partial(_shifted_rotation_errors, joints="body"))
root_re = Definition("root_re", "deg", partial(_wrapped_rotation_errors, joints="root"))
mpjpe = Definition("mpjpe", "cm", partial(_position_errors, joints="all"))
hand_pe = Definition("hand_pe", "cm", partial(_position_errors, joints="hands"))
upper_pe = Definition("upper_pe", "cm", partial(_position_errors, joints="upper"))
lower_pe = Definition("lower_pe", "cm", partial(_position_errors, joints="lower"))
root_pe = Definition("root_pe", "cm", partial(_position_errors, joints="root"))
mpjve = Definition("mpjve", "cm/s", _velocity_errors, context=1)
jitter = Definition("jitter", "m/s^3", partial(_jerk_magnitudes, of="pred"), context=3)
gt_jitter = Definition("gt_jitter", "m/s^3", partial(_jerk_magnitudes, of="gt"), context=3)

DEFINITIONS: dict[str, Definition] = {
    metric.name: metric
    for metric in (
        mpjre, mpjre_body, root_re, mpjpe, hand_pe, upper_pe, lower_pe, root_pe, mpjve, jitter,
        gt_jitter,
    )
}  # fmt: skip
# Jitter measures smoothness, not an error: a perfect prediction scores gt_jitter, not 0.
ERROR_METRICS: tuple[str, ...] = tuple(n for n in DEFINITIONS if n not in ("jitter", "gt_jitter"))
