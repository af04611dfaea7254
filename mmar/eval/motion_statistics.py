"""How a motion set moves: the statistics that hold the synthetic set against real mocap.

Each statistic describes one sequence at 60 fps, on the world joints of the protocol skeleton:

- ``jitter`` is the evaluation's own ``gt_jitter`` (mean jerk magnitude), m/s^3;
- ``speed`` and ``acceleration`` are mean joint magnitudes, m/s and m/s^2;
- ``roughness`` is jitter per unit of speed, 1/s^2: how rough a motion is for how much it moves,
  which a set of another activity mix (more standing, fewer runs) can still be compared on;
- ``velocity_above_5hz`` / ``acceleration_above_5hz`` are the share of the joint velocities' (or
  accelerations') power above 5 Hz, and ``velocity_centroid`` its power-weighted mean frequency;
- ``leg_range`` / ``arm_range`` / ``spine_range`` are the 5-95 percentile span of each local joint
  rotation angle, averaged over the group, in degrees;
- ``foot_contact`` is the share of frames in which an ankle or ball of the foot is within 5 cm of the
  sequence's lowest foot height and moves under 0.2 m/s horizontally (a BVH floor is unknown, so
  height is relative).

:func:`compare` puts a set beside the clips and checks it against :func:`band`: the set's median
must lie within the clips' range, except jitter and roughness, whose target is the lower half of
that range (the clips' minimum to their median). Raw BVH keeps marker and solver noise that AMASS's fitted
bodies (the data the protocols use) do not have; docs/synthetic.md gives the reasoning and table.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.body.skeleton import JOINT_INDEX, Skeleton
from mmar.eval.metrics.functional import gt_jitter

FPS = 60.0
_HIGH_HZ = 5.0
_CONTACT_HEIGHT_M, _CONTACT_SPEED = 0.05, 0.2
_FEET = tuple(JOINT_INDEX[n] for n in ("left_ankle", "right_ankle", "left_foot", "right_foot"))
_RANGES = {
    "leg_range": ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle"),
    "arm_range": ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow"),
    "spine_range": ("spine1", "spine2", "spine3", "neck", "head"),
}
UNITS = {
    "jitter": "m/s^3", "roughness": "1/s^2", "speed": "m/s", "acceleration": "m/s^2", "velocity_above_5hz": "share",
    "acceleration_above_5hz": "share", "velocity_centroid": "Hz", "leg_range": "deg",
    "arm_range": "deg", "spine_range": "deg", "foot_contact": "share",
}  # fmt: skip


def _spectrum(signal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies and the power of ``signal`` ``[T, ...]`` summed over everything but time."""
    power = np.abs(np.fft.rfft(signal - signal.mean(axis=0), axis=0)) ** 2
    return np.fft.rfftfreq(len(signal), 1.0 / FPS), power.reshape(len(power), -1).sum(axis=1)


def sequence_statistics(poses: np.ndarray, trans: np.ndarray) -> dict[str, float]:
    """The statistics of one 60 fps sequence: ``poses`` ``[T, 22, 3]`` axis-angle, ``trans`` ``[T, 3]``."""
    if len(poses) < 8:
        raise ValueError(f"a sequence needs at least 8 frames for its statistics, got {len(poses)}")
    aa = torch.as_tensor(poses, dtype=torch.float64)
    local = axis_angle_to_rotmat(aa)
    _, joints = Skeleton.smplh_male().forward_kinematics(local, torch.as_tensor(trans).double())
    x = joints.numpy()
    velocity, acceleration = np.diff(x, axis=0) * FPS, np.diff(x, 2, axis=0) * FPS**2
    stats = {
        "jitter": float(gt_jitter(joints, joints, aa, aa, fps=FPS)),
        "speed": float(np.linalg.norm(velocity, axis=-1).mean()),
        "acceleration": float(np.linalg.norm(acceleration, axis=-1).mean()),
    }
    stats["roughness"] = stats["jitter"] / max(stats["speed"], 1e-9)
    for name, signal in (("velocity", velocity), ("acceleration", acceleration)):
        hz, power = _spectrum(signal)
        stats[f"{name}_above_5hz"] = float(power[hz > _HIGH_HZ].sum() / max(power.sum(), 1e-12))
        if name == "velocity":
            stats["velocity_centroid"] = float((hz * power).sum() / max(power.sum(), 1e-12))
    trace = np.trace(local.numpy(), axis1=-2, axis2=-1)
    angle = np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))
    span = np.percentile(angle, 95, axis=0) - np.percentile(angle, 5, axis=0)
    for name, group in _RANGES.items():
        stats[name] = float(span[[JOINT_INDEX[j] for j in group]].mean())
    height = x[:, _FEET, 2] - x[:, _FEET, 2].min()
    sliding = np.linalg.norm(np.diff(x[:, _FEET, :2], axis=0), axis=-1) * FPS
    planted = (height[1:] < _CONTACT_HEIGHT_M) & (sliding < _CONTACT_SPEED)
    stats["foot_contact"] = float(planted.any(axis=1).mean())
    return stats


def table(sequences: Iterable[tuple[str, np.ndarray, np.ndarray]]) -> pd.DataFrame:
    """One row of statistics per ``(name, poses, trans)`` sequence, indexed by name."""
    rows = {name: sequence_statistics(poses, trans) for name, poses, trans in sequences}
    return pd.DataFrame.from_dict(rows, orient="index")[list(UNITS)]


def cmu_clips(folder: str | Path) -> Iterable[tuple[str, np.ndarray, np.ndarray]]:
    """The BVH clips in ``folder``, retargeted as ``mmar import-bvh`` does and strided to 60 fps."""
    from mmar.data.bvh import read_bvh, retarget

    paths = sorted(Path(folder).glob("*.bvh"))
    if not paths:
        raise FileNotFoundError(f"{folder}: no .bvh clips to compare with")
    for path in paths:
        bvh = read_bvh(path)
        poses, trans = retarget(bvh)
        stride = max(1, round(bvh.fps / FPS))
        yield path.stem, poses[::stride], trans[::stride]


def band(clips: pd.DataFrame) -> pd.DataFrame:
    """Where a set's median must lie: the clips' range; for jitter and roughness their minimum to
    their median (raw BVH is rougher than the fitted bodies the protocols use)."""
    low, high = clips.min(), clips.max()
    for name in ("jitter", "roughness"):
        high[name] = clips[name].median()
    return pd.DataFrame({"low": low, "high": high})


def compare(motion_set: pd.DataFrame, clips: pd.DataFrame) -> pd.DataFrame:
    """Per statistic: the set's median and 10-90 percentiles, the clips' median and range, the band."""
    limits = band(clips)
    median = motion_set.median()
    return pd.DataFrame(
        {
            "unit": pd.Series(UNITS),
            "set_median": median,
            "set_p10": motion_set.quantile(0.1),
            "set_p90": motion_set.quantile(0.9),
            "clips_median": clips.median(),
            "clips_min": clips.min(),
            "clips_max": clips.max(),
            "band_low": limits["low"],
            "band_high": limits["high"],
            "within": (median >= limits["low"]) & (median <= limits["high"]),
        }
    ).loc[list(UNITS)]
