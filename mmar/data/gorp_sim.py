"""Simulated VR devices on any AMASS-format motion (``data=gorp_sim``), written in the open format.

Each device (:data:`mmar.data.device.DEVICES`) rides its joint (head 15, wrists 20, 21) at a rigid
offset and reports, at its own irregular rate, the pose its joint had a little earlier, with noise
and with bursts of lost tracking. Every condition is a :class:`DeviceSimConfig` knob whose default
is a plausible Meta Quest 3 value, *assumed* (not measured: GORP's statistics are unpublished).
Setting ``rate`` to 60 and every other degradation to zero (offsets included) reproduces the clean
AMASS tracker features exactly (``tests/data/test_gorp_sim.py``).

The random draws of a sequence come from ``(seed, its name)``: the same config and name give the
same file on every machine, and adding or removing other sequences changes nothing.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.body.skeleton import Skeleton
from mmar.data.amass import AmassSequence
from mmar.data.calibration import Offset, resample
from mmar.data.device import DEVICE_JOINTS, DEVICES, KINDS, DeviceSequence, DeviceStream

# Assumed placements, in the joint's frame (SMPL's joint frames are the body frame at rest: x to
# the body's left, y up, z forward). A controller's grip sits ~8 cm along the hand from the wrist
# and ~2 cm below it (the palm faces down at rest), tilted as held in a fist; the headset's
# optical centre ~8 cm above and ~9 cm in front of SMPL's head joint (which is at the skull base).
DEFAULT_OFFSETS = {
    "head": {"translation": [0.0, 0.08, 0.09], "rotation_deg": [-10.0, 0.0, 0.0]},
    "left": {"translation": [0.08, -0.02, 0.01], "rotation_deg": [0.0, -20.0, -35.0]},
    "right": {"translation": [-0.08, -0.02, 0.01], "rotation_deg": [0.0, 20.0, 35.0]},
}
JITTER_CLIP = 0.4  # jitter is clipped to this fraction of the period, so samples stay in order


@dataclass(frozen=True)
class DeviceSimConfig:
    """``data.devices``; the defaults are assumed Quest 3 conditions (see ``conf/data/gorp_sim.yaml``)."""

    rate: float = 72.0  # Hz: Quest 3 refreshes (and tracks) at 72 (default), 90 or 120 Hz
    jitter_ms: float = 1.0  # std of the irregularity of sample times (stamps stay exact)
    latency_ms: float = 10.0  # a sample at time t shows the body at t - latency
    position_noise_mm: float = 1.0  # std per axis, independent per sample
    rotation_noise_deg: float = 0.5  # std per axis of a device-frame rotation vector
    dropout_rate: float = 0.05  # tracking-loss bursts per second per controller (Poisson)
    dropout_seconds: float = 0.5  # mean burst length (exponential): out of the cameras' view
    head_dropout_rate: float = 0.0  # inside-out headset tracking: losses are rare
    left_kind: str = "controller"  # or "hand" (hand tracking: set the hand offsets accordingly)
    right_kind: str = "controller"
    offsets: Mapping[str, Any] = field(default_factory=lambda: DEFAULT_OFFSETS)
    seed: int = 0

    def __post_init__(self) -> None:
        rates = {"rate": self.rate, "dropout_seconds": self.dropout_seconds}
        others = ("jitter_ms", "latency_ms", "position_noise_mm", "rotation_noise_deg")
        bad = [k for k, v in rates.items() if not v > 0]
        bad += [k for k in (*others, "dropout_rate", "head_dropout_rate") if getattr(self, k) < 0]
        if bad:
            raise ValueError(f"data.devices: {bad} out of range (rates > 0, the rest >= 0)")
        for device, kind in (("left", self.left_kind), ("right", self.right_kind)):
            if kind not in KINDS[device]:
                raise ValueError(f"data.devices.{device}_kind={kind!r}: one of {KINDS[device]}")
        unknown = set(self.offsets) - set(DEVICES)
        if unknown:
            raise ValueError(f"data.devices.offsets: unknown devices {sorted(unknown)}")

    def kind(self, device: str) -> str:
        return {"head": "headset", "left": self.left_kind, "right": self.right_kind}[device]

    def offset(self, device: str) -> Offset:
        return Offset.of(self.offsets.get(device))


def _rng(seed: int, name: str, device: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{name}\0{device}".encode()).digest()
    return np.random.default_rng([seed, int.from_bytes(digest[:8], "little")])


def _sample_times(duration: float, config: DeviceSimConfig, rng: np.random.Generator) -> np.ndarray:
    """A clock at ``rate`` covering ``[0, duration]`` (the last sample at or past the end), jittered."""
    period = 1.0 / config.rate
    ticks = np.arange(int(np.ceil(duration * config.rate - 1e-9)) + 1) * period
    jitter = rng.normal(0.0, config.jitter_ms / 1e3, len(ticks))
    return ticks + np.clip(jitter, -JITTER_CLIP * period, JITTER_CLIP * period)


def _lost(
    times: np.ndarray, rate: float, config: DeviceSimConfig, rng: np.random.Generator
) -> np.ndarray:
    """Samples inside Poisson bursts of lost tracking (``rate`` per second, exponential lengths)."""
    duration = times[-1] - times[0]
    starts = rng.uniform(times[0], times[-1], rng.poisson(rate * duration))
    ends = starts + rng.exponential(config.dropout_seconds, len(starts))
    return ((times[:, None] >= starts) & (times[:, None] < ends)).any(axis=1)


def simulate(
    body: AmassSequence, name: str, skeleton: Skeleton, config: DeviceSimConfig
) -> DeviceSequence:
    """Devices on ``body`` (an AMASS motion as read, at its own rate) under ``config``."""
    frames = len(body.poses)
    gt_time = np.arange(frames) / body.source_fps
    local = axis_angle_to_rotmat(torch.from_numpy(body.poses))
    global_rot, positions = skeleton.forward_kinematics(local, torch.from_numpy(body.trans))
    devices = {}
    for device in DEVICES:
        rng = _rng(config.seed, name, device)
        joint = DEVICE_JOINTS[device]
        times = _sample_times(gt_time[-1], config, rng)
        shown = np.clip(times - config.latency_ms / 1e3, 0.0, gt_time[-1])
        # The body between its frames, by the same interpolation calibration uses.
        at = resample(gt_time, global_rot[:, joint], positions[:, joint], shown, max_gap=np.inf)
        rotation, position = config.offset(device).attach(at.rotation, at.position)
        spin = rng.normal(0.0, np.radians(config.rotation_noise_deg), (len(times), 3))
        rotation = rotation @ axis_angle_to_rotmat(torch.from_numpy(spin))
        position = position + torch.from_numpy(
            rng.normal(0.0, config.position_noise_mm / 1e3, (len(times), 3))
        )
        rate = config.head_dropout_rate if device == "head" else config.dropout_rate
        valid = ~_lost(times, rate, config, rng)
        devices[device] = DeviceStream(
            times, rotation.numpy(), position.numpy(), valid, config.kind(device)
        )
    return DeviceSequence(body.path, devices, body, gt_time)
