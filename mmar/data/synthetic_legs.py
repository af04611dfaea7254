"""Legs of the synthetic body: the gait cycle, leg inverse kinematics and placement on the floor.

Conventions (docs/conventions.md): SMPL body axes, Y up, +Z forward, +X the subject's left; ``R_x``
negative flexes a hip, positive bends a knee backwards and points the toes down. Leg targets live
in the *heading frame* (the body frame turned only by the walking direction), relative to the root,
and are solved for the true rest bones of the protocol skeleton, so planted feet land exactly
where they are meant to. The right leg is the left one mirrored (``M R M``, ``M = diag(-1, 1, 1)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.body.skeleton import Skeleton
from mmar.data.synthetic_motions import Style, gaussian_smooth

DUTY = 0.6  # stance fraction of a gait cycle: 10% double support at each step
FEET = ((7, 10), (8, 11))  # ankle and ball of each foot: the points that touch the floor
_MIRROR = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
_GLIDE = 0.06  # swing fractions at both ends where the foot keeps the stance speed (no slide)
_PELVIS_DIP_MPS = 0.3  # vertical speed at which the pelvis takes the dip of the gait's reach
_PELVIS_SMOOTH_S = 0.03  # rounding of that dip's corners
_HANDOVER_M = 0.003  # softness of the lowest-point minimum where support changes foot
_LANDING_S = 0.04  # rounding of the take-off and landing velocity change
_CONTACT_M = 0.01  # scale of the height difference that decides which foot carries the body


def rot(axis: int, angle: np.ndarray | float, frames: int) -> Tensor:
    """``[frames, 3, 3]`` rotations about body axis ``axis`` (0 = X, 1 = Y, 2 = Z)."""
    aa = torch.zeros(frames, 3, dtype=torch.float64)
    aa[:, axis] = torch.as_tensor(angle, dtype=torch.float64)
    return axis_angle_to_rotmat(aa)


def chain(frames: int, *rotations: tuple[int, np.ndarray | float]) -> Tensor:
    """The product of elementary rotations, leftmost outermost."""
    out = torch.eye(3, dtype=torch.float64).expand(frames, 3, 3)
    for axis, angle in rotations:
        out = out @ rot(axis, angle, frames)
    return out


def mirror(rotmat: Tensor) -> Tensor:
    return _MIRROR @ rotmat @ _MIRROR


def _cycle_table(stance: np.ndarray, swing: np.ndarray, sigma: float) -> np.ndarray:
    """A periodic profile over one gait cycle, circularly smoothed (``sigma`` in cycles)."""
    table = np.concatenate([stance, swing])
    width = sigma * len(table)
    kernel = np.exp(-0.5 * (np.arange(-int(4 * width), int(4 * width) + 1) / width) ** 2)
    padded = np.pad(table, int(4 * width), mode="wrap")
    return np.convolve(padded, kernel / kernel.sum(), mode="valid")


def _swing_return(s: np.ndarray) -> np.ndarray:
    """Foot position over the swing, from -0.5 back to +0.5 stance excursions.

    At both ends the foot keeps the stance speed (stationary in the world) while it rises and
    settles; in between a Hermite curve with matching slopes carries it forward, overshooting a
    little before it retracts onto the floor, as a real swing does.
    """
    slope = -(1.0 - DUTY) / DUTY  # d(position)/d(s) of stance, in swing time
    a, b, m = -0.5 + slope * _GLIDE, 0.5 - slope * _GLIDE, slope * (1.0 - 2.0 * _GLIDE)
    h = (np.clip(s, _GLIDE, 1.0 - _GLIDE) - _GLIDE) / (1.0 - 2.0 * _GLIDE)
    hermite = a * (2 * h**3 - 3 * h**2 + 1) + b * (3 * h**2 - 2 * h**3)
    hermite += m * (2 * h**3 - 3 * h**2 + h)  # both end slopes m
    ends = np.where(s < _GLIDE, -0.5 + slope * s, 0.5 + slope * (s - 1.0))
    return np.where((s < _GLIDE) | (s > 1.0 - _GLIDE), ends, hermite)


_U = np.linspace(0.0, 1.0, 512, endpoint=False)
_STANCE, _SWING = _U[_U < DUTY] / DUTY, (_U[_U >= DUTY] - DUTY) / (1.0 - DUTY)
# Per unit of stance excursion, the foot's position along the walking direction: constant backward
# speed in stance, so the body moves steadily over a planted foot.
_EXCURSION = _cycle_table(0.5 - _STANCE, _swing_return(_SWING), sigma=0.015)
# Swing lift (per unit of lift height): it starts and ends within the glides, so a foot leaves and
# meets the floor while stationary; the power keeps it high until late in the swing.
_RISE = np.clip((_SWING - _GLIDE / 2) / (1 - _GLIDE), 0, 1)
_LIFT = _cycle_table(0.0 * _STANCE, np.sin(np.pi * _RISE) ** 1.5, sigma=0.015)
# Foot pitch (positive: toes down): flat in stance, the heel rising at push-off, back in swing.
_TOE = _cycle_table(
    np.interp(_STANCE, [0.0, 0.6, 1.0], [0.0, 0.0, 0.3]),
    np.interp(_SWING, [0.0, 0.35, 0.7, 1.0], [0.3, -0.05, -0.05, 0.0]),
    sigma=0.02,
)


def _profile(table: np.ndarray, cycles: np.ndarray) -> np.ndarray:
    grid = np.arange(len(table) + 1)
    return np.interp((cycles % 1.0) * len(table), grid, np.append(table, table[0]))


@dataclass(frozen=True)
class Gait:
    """Per-frame gait signals; all vanish smoothly (through ``weight``) when standing."""

    weight: np.ndarray  # 0 standing .. 1 walking
    speed: np.ndarray  # m/s
    steps_hz: np.ndarray
    cycles: np.ndarray  # phase of the left leg, in cycles (0 = left heel strike)
    turn: np.ndarray  # rad/s, positive to the left
    sway: np.ndarray  # +1 over the middle of the left stance, -1 of the right one
    yaw: np.ndarray  # pelvis rotation: the forward leg's hip leads

    @classmethod
    def from_controls(cls, c: dict, style: Style, fps: float, rng: np.random.Generator) -> Gait:
        speed = np.maximum(c["speed"], 0.0)
        ramp = np.clip(speed / 0.35, 0.0, 1.0)
        weight = ramp**2 * (3.0 - 2.0 * ramp)
        steps_hz = style.cadence * (1.3 + 0.6 * speed)
        cycles = rng.uniform() + np.cumsum(steps_hz / 2.0) / fps
        sway = weight * np.cos(2 * np.pi * (cycles - DUTY / 2))
        yaw = -weight * (0.04 + 0.04 * speed) * np.cos(2 * np.pi * cycles)
        return cls(weight, speed, steps_hz, cycles, c["turn"] * weight, sway, yaw)


@dataclass(frozen=True)
class _Leg:
    """Rest bones of one leg (metres, the right leg mirrored into the left's frame)."""

    hip: Tensor  # hip - root
    thigh: Tensor  # knee - hip
    shin: Tensor  # ankle - knee
    foot: np.ndarray  # ball - ankle

    @classmethod
    def of(cls, skeleton: Skeleton, side: str) -> _Leg:
        hip, knee, ankle, ball = (1, 4, 7, 10) if side == "l" else (2, 5, 8, 11)
        sign = torch.tensor([1.0 if side == "l" else -1.0, 1.0, 1.0], dtype=torch.float64)
        j = skeleton.rest_joints * sign
        foot = (j[ball] - j[ankle]).numpy()
        return cls(j[hip] - j[0], j[knee] - j[hip], j[ankle] - j[knee], foot)

    def extension(self, knee: np.ndarray) -> np.ndarray:
        """Hip-to-ankle distance with the knee bent by ``knee``."""
        shin = rot(0, knee, len(knee)) @ self.shin
        return (self.thigh + shin).norm(dim=-1).numpy()

    def pivot(self, toe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far the ankle rises and moves forward when the foot pitches ``toe`` about its ball."""
        _, down, ahead = self.foot  # down < 0: the ball is below the ankle
        rise = down * (1 - np.cos(toe)) + ahead * np.sin(toe)
        return rise, ahead * (1 - np.cos(toe)) - down * np.sin(toe)

    def solve(self, target: np.ndarray, toe_out: float) -> tuple[Tensor, np.ndarray]:
        """Thigh rotation (heading frame) and knee angle that put the ankle at ``target`` [N, 3]
        from the hip, for the true (slightly bent) rest bones; the knee turns out by
        ``toe_out / 2`` with the foot."""
        t, s, n = self.thigh.numpy(), self.shin.numpy(), len(target)
        # |thigh + R_x(knee) shin|^2 = c + 2 (a cos(knee) + b sin(knee)): solve for the knee.
        a, b = t[1] * s[1] + t[2] * s[2], t[2] * s[1] - t[1] * s[2]
        c = t @ t + s @ s + 2 * t[0] * s[0]
        cos = np.clip((np.sum(target**2, axis=1) - c) / (2 * np.hypot(a, b)), -1.0, 1.0)
        knee = np.maximum(np.arctan2(b, a) + np.arccos(cos), 0.0)  # no hyperextension
        bent = (self.thigh + rot(0, knee, n) @ self.shin).unsqueeze(-1)  # hip to ankle, thigh frame
        leg = (rot(1, 0.5 * toe_out, n) @ bent).squeeze(-1).numpy()
        lean = np.arctan2(leg[:, 2], -leg[:, 1])
        side = np.arcsin(leg[:, 0] / np.linalg.norm(leg, axis=1))
        aim = target.copy()
        for _ in range(3):  # pitch and roll do not commute: a few corrections of the aim
            length = np.linalg.norm(aim, axis=1)
            pitch = np.arcsin(np.clip(aim[:, 2] / length, -1, 1))
            roll = np.arcsin(np.clip(aim[:, 0] / (length * np.cos(pitch)), -1, 1))
            thigh = chain(n, (2, roll - side), (0, lean - pitch), (1, 0.5 * toe_out))
            aim = aim + target - (thigh @ bent).squeeze(-1).numpy()
        return thigh, knee


def _slow_below(values: np.ndarray, slope: float, sigma: float) -> np.ndarray:
    """A smooth curve under ``values`` whose rate of change stays near ``slope`` per frame: the
    largest ``slope``-Lipschitz function below them (two cumulative minima), then smoothed."""
    ramp = slope * np.arange(len(values))
    ahead = ramp + np.minimum.accumulate(values - ramp)
    behind = -ramp + np.minimum.accumulate((values + ramp)[::-1])[::-1]
    return gaussian_smooth(np.minimum(ahead, behind), sigma)


def _soft_min(values: np.ndarray, width: float, axis: int = 0) -> np.ndarray:
    """Smooth minimum, never above the true one (by at most ``width * log(n)``)."""
    low = values.min(axis=axis, keepdims=True)
    spread = np.exp(-(values - low) / width).sum(axis=axis, keepdims=True)
    return (low - width * np.log(spread)).squeeze(axis)


@dataclass(frozen=True)
class _Step:
    """Where one leg wants its ankle, from the root in the heading frame (left-leg axes)."""

    leg: _Leg
    hip: np.ndarray  # [N, 3] hip position
    lateral: np.ndarray  # ankle, outwards
    forward: np.ndarray  # ankle, forwards
    still: np.ndarray  # ankle, forwards, were the subject not walking
    heel_up: np.ndarray  # ankle rise of a heel lifted about the ball of the foot
    lift: np.ndarray  # ankle rise of a swinging foot
    toe: np.ndarray  # foot pitch, positive toes down

    def root_height(self, knee: np.ndarray, walking: bool = True) -> np.ndarray:
        """The root's height above the floor-level flat ankle with this leg extended (knee at
        ``knee``) and its foot planted."""
        forward = self.forward if walking else self.still
        offset = (self.lateral - self.hip[:, 0]) ** 2 + (forward - self.hip[:, 2]) ** 2
        down = np.sqrt(np.maximum(self.leg.extension(knee) ** 2 - offset, 0.01))
        return down - self.hip[:, 1] + (self.heel_up if walking else 0.0)


def _step(skeleton, side: str, c: dict, style: Style, gait: Gait, frame: Tensor, shift) -> _Step:
    leg, u = _Leg.of(skeleton, side), gait.cycles + (0.0 if side == "l" else 0.5)
    toe = gait.weight * (0.6 + 0.4 * gait.speed) * _profile(_TOE, u)
    lift = gait.weight * (0.07 + 0.04 * gait.speed) * _profile(_LIFT, u)
    heel_up, heel_forward = leg.pivot(np.maximum(toe, 0.0))
    rest = (leg.hip + leg.thigh + leg.shin).numpy()  # the ankle at rest
    lateral = rest[0] + style.stance_width + (-shift if side == "l" else shift)
    # Turning about the pelvis moves the inner foot back and the outer one forward: the inner foot
    # takes shorter steps so that both carry the body at the same speed.
    stride = gait.speed - (1 if side == "l" else -1) * gait.turn * lateral
    excursion = 2 * DUTY * stride / gait.steps_hz * _profile(_EXCURSION, u)
    still = rest[2] + 0.2 * np.clip(c["crouch"], 0.0, 1.0)  # crouching sits back over the feet
    hip = (frame @ leg.hip).numpy()
    return _Step(leg, hip, lateral, still + excursion + heel_forward, still, heel_up, lift, toe)


def pose_legs(
    local: Tensor, skeleton: Skeleton, c: dict, style: Style, gait: Gait, pelvis: Tensor, shift, fps
) -> None:
    """Hips, knees and ankles into ``local``; ``pelvis`` is the root rotation in the heading frame,
    ``shift`` [N] how far the pelvis moves to the left over the feet.

    Planted feet are put at one depth below the root: a smooth curve just under what every planted
    leg can reach, so the knees give a little where the legs swap and the pelvis moves smoothly
    instead of vaulting over stiff legs.
    """
    n, crouch = len(gait.speed), np.clip(c["crouch"], 0.0, 1.0)
    # Crouching is a knee angle, not a leg length: near full extension the knee angle of a given
    # length has a square-root singularity, which would turn smooth dips into jerks.
    flexion = style.knee_bend + 0.1 * gait.weight + 1.9 * crouch
    steps = {"l": _step(skeleton, "l", c, style, gait, pelvis, shift)}
    steps["r"] = _step(skeleton, "r", c, style, gait, mirror(pelvis), shift)
    # Walking lowers the reach of the planted legs most where they swap (a swinging foot holds
    # nothing up); the pelvis takes that dip at a walker's vertical speed, the knees giving what
    # the legs lack.
    standing = np.stack([s.root_height(flexion, walking=False) for s in steps.values()])
    base = _soft_min(standing, 0.01)
    planted = np.min([s.root_height(flexion) + 5.0 * s.lift for s in steps.values()], axis=0)
    shortfall = np.minimum(planted - base, 0.0)
    dip = _slow_below(shortfall, _PELVIS_DIP_MPS / fps, _PELVIS_SMOOTH_S * fps)
    for side, (hip_j, knee_j, ankle_j) in (("l", (1, 4, 7)), ("r", (2, 5, 8))):
        step = steps[side]
        # A swinging leg may fall short of the depth; a jump tucks the legs up in the air.
        reach = _soft_min(np.stack([base + dip, step.root_height(flexion + c["tuck"])]), 0.01)
        ankle = np.stack([step.lateral, step.heel_up + step.lift - reach, step.forward], axis=1)
        thigh, knee = step.leg.solve(ankle - step.hip, style.toe_out)
        foot = chain(n, (1, style.toe_out), (0, step.toe))
        if side == "r":
            thigh, foot = mirror(thigh), mirror(foot)
        local[:, hip_j], local[:, knee_j] = pelvis.transpose(1, 2) @ thigh, rot(0, knee, n)
        local[:, ankle_j] = (thigh @ local[:, knee_j]).transpose(1, 2) @ foot


def place_on_floor(skeleton: Skeleton, local: Tensor, c: dict, fps: float, start_xy) -> np.ndarray:
    """Root translation ``[N, 3]``: lowest foot point on the floor, feet in contact not sliding."""
    zero = torch.zeros(len(local), 3, dtype=torch.float64)
    positions = skeleton.forward_kinematics(local, zero)[1].numpy()
    feet = positions[:, [j for pair in FEET for j in pair]].reshape(-1, 2, 2, 3)
    support = -_soft_min(feet[..., 2].reshape(len(local), 4), _HANDOVER_M, axis=1)
    frames, airborne = np.arange(len(local)), c["flight"] > 0.5
    if airborne.all():
        raise ValueError("a take cannot be airborne on every frame")
    # In flight the body follows the ballistic arc between take-off and landing height, not its
    # feet; a positive kernel rounds take-off and landing and only ever lifts the body.
    support = np.interp(frames, frames[~airborne], support[~airborne])
    height = support + gaussian_smooth(c["hop"], _LANDING_S * fps)

    # The lower foot carries the body (and its lower point within the foot); nothing does in flight.
    z = feet[..., 2] + support[:, None, None]
    point_w = np.exp(-(z - z.min(axis=2, keepdims=True)) / _CONTACT_M)
    contact_xy = (point_w[..., None] * feet[..., :2]).sum(axis=2) / point_w.sum(axis=2)[..., None]
    lowest = z.min(axis=2)
    foot_w = np.exp(-(lowest - lowest.min(axis=1, keepdims=True)) / _CONTACT_M)
    grounded = 1.0 - gaussian_smooth(c["flight"], _LANDING_S * fps)
    foot_w *= (grounded / foot_w.sum(axis=1))[:, None]
    slide = (foot_w[1:, :, None] * np.diff(contact_xy, axis=0)).sum(axis=1)
    xy = np.asarray(start_xy, dtype=np.float64) - np.cumsum(np.r_[[[0.0, 0.0]], slide], axis=0)
    return np.concatenate([xy, height[:, None]], axis=1)
