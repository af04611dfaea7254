"""Motion primitives of the synthetic set: a subject's style, a take's plan, its control signals.

A take is a sequence of segments (walk, idle, reach, ...). Each segment writes target *levels* into
named control channels (speed, crouch depth, arm directions, where the head looks); the levels are
smoothed so that neighbouring segments blend, and *events* (a jump's dip, flight and arm swing) are
added on top with their own smooth timing. A channel is a latent variable that drives the upper and
the lower body together (crouch depth bends the knees and lowers the head; a jump's phase moves
hands and legs), which is what makes the legs recoverable from head and wrist trackers.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

KINDS = ("walk", "idle", "reach", "crouch", "jump", "wave", "point", "clap")
_DURATION = {
    "walk": (2.0, 4.0), "idle": (1.5, 3.0), "reach": (2.0, 4.0), "crouch": (2.0, 3.5),
    "jump": (1.8, 3.2), "wave": (2.0, 3.0), "point": (1.5, 3.0), "clap": (1.5, 2.5),
}  # fmt: skip
_ODDS = np.array([3.0, 1.5, 1.5, 1.0, 1.0, 1.0, 1.0, 1.0])  # walking is the most common activity
_WALK_SPEEDS = (0.5, 0.9, 1.2, 1.5)  # m/s: stroll, slow, normal, brisk
_LEVEL_BLEND_S = 0.25  # sigma of the blend between segments
_GRAVITY = 9.81


@dataclass(frozen=True)
class Style:
    """How one subject stands and moves (the skeleton itself is fixed by the protocol)."""

    stance_width: float  # extra lateral foot offset per side, m
    knee_bend: float  # knee flexion when standing, rad
    spine_lean: float  # forward lean of the spine, rad
    head_pitch: float  # habitual head pitch, rad (positive looks down)
    arm_carry: float  # abduction of a hanging arm, rad
    elbow_rest: float  # flexion of a relaxed elbow, rad
    arm_swing: float  # scale of the gait arm swing
    cadence: float  # scale of the step rate
    toe_out: float  # outward yaw of the feet, rad

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        u = rng.uniform
        return cls(
            stance_width=u(0.0, 0.07), knee_bend=u(0.05, 0.25), spine_lean=u(-0.05, 0.2),
            head_pitch=u(-0.1, 0.25), arm_carry=u(0.05, 0.25), elbow_rest=u(0.1, 0.4),
            arm_swing=u(0.6, 1.4), cadence=u(0.9, 1.1), toe_out=u(0.0, 0.25),
        )  # fmt: skip


@dataclass(frozen=True)
class Segment:
    kind: str
    start: float  # s
    end: float  # s


def plan_take(
    rng: np.random.Generator, seconds: float, first: str | None = None
) -> tuple[Segment, ...]:
    """Consecutive segments covering ``[0, seconds]``; ``first`` fixes the kind of the first one."""
    if not np.isfinite(seconds) or seconds <= 0:
        raise ValueError(f"a take needs a positive duration, got {seconds} s")
    if first is not None and first not in KINDS:
        raise ValueError(f"unknown motion kind {first!r}; known: {', '.join(KINDS)}")
    segments: list[Segment] = []
    start = 0.0
    while start < seconds:
        kind = first if first and not segments else str(rng.choice(KINDS, p=_ODDS / _ODDS.sum()))
        end = min(start + rng.uniform(*_DURATION[kind]), seconds)
        if seconds - end < 1.0:  # no stub segment too short to do anything at the end
            end = seconds
        segments.append(Segment(kind, start, end))
        start = end
    return tuple(segments)


def arm_angles(elevation: np.ndarray | float, azimuth: np.ndarray | float) -> tuple:
    """(flex, abd) of an arm pointing at ``elevation`` above horizontal, ``azimuth`` outwards.

    The arm rotation is ``R_x(-flex) R_z(abd - pi/2)`` (``synthetic_pose.arm_rotations``), which
    points the arm at ``(lateral sin(abd), up -cos(abd) cos(flex), forward cos(abd) sin(flex))``.
    """
    lateral = np.sin(azimuth) * np.cos(elevation)
    forward = np.cos(azimuth) * np.cos(elevation)
    return np.arctan2(forward, -np.sin(elevation)), np.arcsin(lateral)


class Controls:
    """Per-frame control channels of one take, at ``fps``."""

    def __init__(self, style: Style, frames: int, fps: float):
        self.fps, self.frames = fps, frames
        self.t = np.arange(frames) / fps
        hang = {"flex": 0.05, "abd": style.arm_carry, "twist": 0.0, "elbow": style.elbow_rest}
        defaults = {
            "speed": 0.0, "turn": 0.0, "crouch": 0.0, "bend": 0.0, "shift": 0.0,
            "look_yaw": 0.0, "look_pitch": 0.0, "l_wave": 0.0, "r_wave": 0.0, "clap": 0.0,
            "wave_hz": 2.0, "clap_hz": 2.5,
            **{f"{side}_{k}": v for side in "lr" for k, v in hang.items()},
        }  # fmt: skip
        self.levels = {name: np.full(frames, value) for name, value in defaults.items()}
        self.events = {name: np.zeros(frames) for name in (*defaults, "hop", "tuck", "flight")}

    def set(self, start: float, end: float, **values: float) -> None:
        span = slice(*np.searchsorted(self.t, (start, end)))
        for name, value in values.items():
            self.levels[name][span] = value

    def add(self, name: str, values: np.ndarray) -> None:
        self.events[name] += values

    def bump(self, start: float, end: float) -> np.ndarray:
        """A C1 bump ``sin^2`` that is 0 outside ``[start, end]`` and peaks at 1 in the middle."""
        s = np.clip((self.t - start) / (end - start), 0.0, 1.0)
        return np.sin(np.pi * s) ** 2

    def result(self) -> dict[str, np.ndarray]:
        sigma = _LEVEL_BLEND_S * self.fps
        out = {name: gaussian_smooth(v, sigma) for name, v in self.levels.items()}
        return {name: out.get(name, 0.0) + v for name, v in self.events.items()} | {"t": self.t}


def gaussian_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian filter (``sigma`` in frames) along axis 0, edges padded with the end values."""
    radius = max(1, int(4 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    padded = np.pad(x, (radius, radius), mode="edge")
    return np.convolve(padded, kernel / kernel.sum(), mode="valid")


def smooth_noise(rng: np.random.Generator, frames: int, sigma: float, scale: float) -> np.ndarray:
    """Band-limited noise of standard deviation about ``scale`` (``sigma`` in frames)."""
    noise = gaussian_smooth(rng.standard_normal(frames), sigma)
    return noise * scale / max(float(noise.std()), 1e-9)


def _pieces(rng: np.random.Generator, seg: Segment, most: int) -> list[tuple[float, float]]:
    count = int(rng.integers(1, most + 1))
    cuts = np.sort(rng.uniform(0.3, 0.7, count - 1) + np.arange(count - 1)) / count
    edges = seg.start + (seg.end - seg.start) * np.concatenate([[0.0], cuts, [1.0]])
    return list(itertools.pairwise(edges))


def _walk(c: Controls, seg: Segment, rng: np.random.Generator) -> None:
    speed = rng.choice(_WALK_SPEEDS) * rng.uniform(0.9, 1.1)
    c.set(seg.start, seg.end, speed=speed, look_pitch=0.1)
    for a, b in _pieces(rng, seg, 3):
        # Slow walkers turn on wider circles: in-place pivots are not modelled (feet would slide).
        turn = rng.choice([0.0, rng.uniform(-0.9, 0.9) * min(1.0, speed / 1.2)])
        c.set(a, b, turn=turn, look_yaw=0.3 * turn)


def _idle(c: Controls, seg: Segment, rng: np.random.Generator) -> None:
    c.set(seg.start, seg.end, shift=rng.uniform(0.015, 0.04))
    for a, b in _pieces(rng, seg, 3):
        c.set(a, b, look_yaw=rng.uniform(-0.6, 0.6), look_pitch=rng.uniform(-0.1, 0.2))


def _reach(c: Controls, seg: Segment, rng: np.random.Generator) -> None:
    """Hands to targets from the floor to overhead; low targets bend the torso and the knees."""
    for a, b in _pieces(rng, seg, 3):
        height = rng.uniform(0.15, 2.0)
        low = np.clip((1.0 - height) / 0.85, 0.0, 1.0)
        # Capped at 63 degrees (with the roll below, the shoulder stays clear of a half-turn, where
        # its axis-angle would wrap).
        elevation = np.arcsin(np.clip((height - 1.4) / 0.62, -0.93, 0.89))
        hold = a + 0.7 * (b - a)  # then the arms return to hang before the next target
        c.set(a, hold, crouch=0.75 * low, bend=0.9 * low, look_pitch=0.4 * low - 0.6 * elevation)
        for side in str(rng.choice(["l", "r", "lr"])):  # one hand or both
            flex, abd = arm_angles(elevation, rng.uniform(-0.3, 0.9))
            roll = 0.6 * max(0.0, flex - np.pi / 2)  # a raised humerus rolls outwards, as in life
            c.set(a, hold, **_arm(side, flex=flex, abd=abd, twist=roll, elbow=0.15))


def _crouch(c: Controls, seg: Segment, rng: np.random.Generator) -> None:
    for a, b in _pieces(rng, seg, 2):
        depth, hold = rng.uniform(0.35, 1.0), a + 0.65 * (b - a)
        c.set(a, hold, crouch=depth, look_pitch=0.15)
        for side in "lr":  # arms forward for balance
            c.set(a, hold, **_arm(side, flex=0.9 * depth, elbow=0.5))


def _jump(c: Controls, seg: Segment, rng: np.random.Generator) -> None:
    """Dip, take-off with an arm swing, ballistic flight with tucked legs, landing dip."""
    take_off = seg.start + rng.uniform(0.6, 0.9)
    while True:
        height = rng.uniform(0.08, 0.3)
        flight = 2.0 * np.sqrt(2.0 * height / _GRAVITY)
        land = take_off + flight
        if land + 0.6 > seg.end:
            return
        dip = rng.uniform(0.35, 0.7) * c.bump(take_off - 0.55, take_off)
        dip += rng.uniform(0.25, 0.5) * c.bump(land, land + 0.55)
        s = np.clip((c.t - take_off) / flight, 0.0, 1.0)
        swing = rng.uniform(0.8, 1.8) * c.bump(take_off - 0.3, land + 0.25)
        swing -= 0.6 * c.bump(take_off - 0.55, take_off - 0.1)  # arms back during the dip
        elbows = 0.4 * c.bump(take_off - 0.3, land + 0.25)
        for name, values in {
            "crouch": dip, "bend": 0.5 * dip, "hop": 4.0 * height * s * (1.0 - s),
            "tuck": rng.uniform(0.4, 1.2) * c.bump(take_off, land),  # knee flexion, rad
            "flight": ((c.t >= take_off) & (c.t <= land)).astype(float),
            "l_flex": swing, "r_flex": swing, "l_elbow": elbows, "r_elbow": elbows,
            "look_pitch": 0.2 * c.bump(land - 0.05, land + 0.5),
        }.items():  # fmt: skip
            c.add(name, values)
        take_off = land + rng.uniform(0.7, 1.2)


def _side(rng: np.random.Generator) -> str:
    return str(rng.choice(["l", "r"]))


def _arm(side: str, **angles: float) -> dict[str, float]:
    return {f"{side}_{name}": value for name, value in angles.items()}


def _wave(c: Controls, seg: Segment, rng: np.random.Generator) -> None:
    side, elevation, azimuth = _side(rng), rng.uniform(0.0, 0.5), rng.uniform(0.6, 1.1)
    flex, abd = arm_angles(elevation, azimuth)
    # The twist that stands the forearm upright for this upper-arm direction (fitted numerically).
    twist = 0.1 + 1.2 * elevation * azimuth
    c.set(seg.start, seg.end, **_arm(side, flex=flex, abd=abd, twist=twist, elbow=1.5))
    c.set(seg.start, seg.end, **_arm(side, wave=rng.uniform(0.3, 0.6)))
    c.set(seg.start, seg.end, wave_hz=rng.uniform(1.5, 2.5), look_yaw=0.3 if side == "l" else -0.3)


def _point(c: Controls, seg: Segment, rng: np.random.Generator) -> None:
    for a, b in _pieces(rng, seg, 2):
        side, elevation, azimuth = _side(rng), rng.uniform(-0.4, 0.4), rng.uniform(-0.2, 0.8)
        flex, abd = arm_angles(elevation, azimuth)
        yaw = 0.8 * azimuth if side == "l" else -0.8 * azimuth  # the head follows the finger
        end = a + 0.75 * (b - a)
        c.set(a, end, look_yaw=yaw, look_pitch=-0.6 * elevation)
        c.set(a, end, **_arm(side, flex=flex, abd=abd, elbow=0.05))


def _clap(c: Controls, seg: Segment, rng: np.random.Generator) -> None:
    """Hands together in front of the chest (6-7 cm between the wrists), opening by ``clap``."""
    flex, abd = arm_angles(rng.uniform(-0.7, -0.4), -0.1)
    for side in "lr":
        c.set(seg.start, seg.end, **_arm(side, flex=flex, abd=abd, twist=0.8, elbow=0.9))
    c.set(seg.start, seg.end, clap=rng.uniform(0.15, 0.3), clap_hz=rng.uniform(1.8, 3.0))


_FILL = {"walk": _walk, "idle": _idle, "reach": _reach, "crouch": _crouch, "jump": _jump,
         "wave": _wave, "point": _point, "clap": _clap}  # fmt: skip


def build_controls(
    rng: np.random.Generator, style: Style, plan: tuple[Segment, ...], fps: float
) -> dict[str, np.ndarray]:
    """The control channels of a planned take, plus a little fidgeting so no two frames repeat."""
    frames = round(plan[-1].end * fps) + 1
    controls = Controls(style, frames, fps)
    for segment in plan:
        _FILL[segment.kind](controls, segment, rng)
    out = controls.result()
    fidget = {"look_yaw": 0.08, "look_pitch": 0.04, "l_flex": 0.04, "r_flex": 0.04}
    for name, scale in fidget.items():
        out[name] = out[name] + smooth_noise(rng, frames, 0.4 * fps, scale)
    return out
