"""Device poses -> the tracked joints' 60 fps poses and tracker features, with a validity mask.

Three steps per device (:func:`device_features`):

1. **Rigid offset.** A device sits at a fixed pose in its joint's frame: ``R_device = R_joint R_o``,
   ``p_device = p_joint + R_joint t`` (a controller in the palm, the headset in front of the head).
   :class:`Offset` removes it. Offsets are given (``fixed``) or estimated by least squares against
   the ground-truth body: ``t`` = the mean of ``R_joint^T (p_device - p_joint)`` (the exact
   minimiser of ``sum |p_device - p_joint - R_joint t|^2``, as ``R_joint`` is orthogonal) and
   ``R_o`` = the rotation nearest the sum of ``R_joint^T R_device`` (Procrustes: the chordal
   mean). :class:`OffsetFit` holds these sums, so one sequence or a whole training split fits alike.
   One bad recording must not move a split's offset, so the fit is robust in two ways, neither of
   which touches clean data: a frame whose device is more than :data:`MAX_DEVICE_DISTANCE_M` from
   its joint is left out (a controller is held within ~0.5 m of the wrist joint, a headset within
   ~0.3 m of the head joint: 1 m is generous, and beyond it the device is not on that joint); and
   from :data:`MIN_RECORDINGS_TO_COMPARE` recordings on, a recording whose own offset is more than
   :data:`MAX_OFFSET_SPREAD_M` from the median of the recordings' offsets, or rotated more than
   :data:`MAX_OFFSET_SPREAD_DEG` from their median rotation, is left out (logged): a grip or headset fit
   varies by centimetres and degrees between sessions, a misregistered world by much more.
2. **Resampling** onto the body's 60 fps frame times (:func:`resample`): positions linearly,
   rotations by slerp (``R_a exp(w log(R_a^T R_b))``), between the valid samples around each frame.
3. **Validity.** A frame is observed when valid samples bracket it no more than ``max_gap`` apart
   (a sample at the frame's time brackets it alone). Other frames are filled, never zeroed: ``hold``
   keeps the last valid pose (the first one before tracking starts), ``interpolate`` bridges the gap
   (holding at the ends). ``tracker_mask`` is 1 on observed frames and 0 on filled ones.

Then the trackers are the usual features (:func:`mmar.data.features.tracker_features`) of the
calibrated joint poses, and targets, positions, head and aa come from the ground-truth body as for
AMASS. The mask of a frame describes that frame's pose; its velocity features also use the frame
before.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import roma
import torch
from torch import Tensor

from mmar.body.rotations import (
    axis_angle_to_rotmat,
    relative_rotation,
    rotmat_to_axis_angle,
)
from mmar.body.skeleton import Skeleton
from mmar.data.amass import SequenceError
from mmar.data.device import DEVICE_JOINTS, DeviceSequence, get_adapter, with_mask
from mmar.data.features import MotionFeatures, compute_features, tracker_features
from mmar.layout import TRACKER_DIM

log = logging.getLogger(__name__)
OFFSET_MODES = ("train", "sequence", "fixed")
MAX_DEVICE_DISTANCE_M = 1.0  # device to its joint: controller ~0.5 m, headset ~0.3 m at most
MAX_OFFSET_SPREAD_M = 0.2  # a recording's offset translation from the recordings' median
MAX_OFFSET_SPREAD_DEG = 45.0  # a recording's offset rotation from the recordings' median
MIN_RECORDINGS_TO_COMPARE = 3  # fewer have no majority to tell the odd one
FILL_MODES = ("interpolate", "hold")
JOINT_DEVICES = {joint: device for device, joint in DEVICE_JOINTS.items()}


def _f64(x: Any) -> Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


@dataclass(frozen=True)
class Offset:
    """The device's pose in its joint's frame: ``rotation [3, 3]`` and ``translation [3]`` (m)."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def of(cls, config: Mapping[str, Any] | None) -> Offset:
        """From ``{translation: [x, y, z] m, rotation_deg: [rx, ry, rz]}`` (a rotation vector)."""
        config = dict(config or {})
        unknown = set(config) - {"translation", "rotation_deg"}
        if unknown:
            raise ValueError(f"offset: unknown keys {sorted(unknown)} (translation, rotation_deg)")
        rotvec = np.radians(np.asarray(config.get("rotation_deg", [0.0, 0.0, 0.0]), dtype=float))
        translation = np.asarray(config.get("translation", [0.0, 0.0, 0.0]), dtype=float)
        if rotvec.shape != (3,) or translation.shape != (3,):
            raise ValueError(
                f"offset: translation and rotation_deg must be 3 numbers, got {config}"
            )
        return cls(axis_angle_to_rotmat(_f64(rotvec)).numpy(), translation)

    def config(self) -> dict[str, list[float]]:
        rotvec = np.degrees(rotmat_to_axis_angle(_f64(self.rotation)).numpy())
        return {"translation": self.translation.tolist(), "rotation_deg": rotvec.tolist()}

    def attach(self, rotation: Tensor, position: Tensor) -> tuple[Tensor, Tensor]:
        """Joint poses ``[..., 3, 3]``, ``[..., 3]`` -> the device's poses."""
        t = _f64(self.translation).to(position)
        return rotation @ _f64(self.rotation).to(rotation), position + rotation @ t

    def detach(self, rotation: Tensor, position: Tensor) -> tuple[Tensor, Tensor]:
        """Device poses -> the joint's poses (the inverse of :meth:`attach`)."""
        joint = rotation @ _f64(self.rotation).to(rotation).transpose(-1, -2)
        return joint, position - joint @ _f64(self.translation).to(position)


@dataclass(frozen=True)
class _Part:
    """One recording's sums (one :meth:`OffsetFit.add`), kept to compare recordings."""

    source: str
    rotation_sum: np.ndarray
    translation_sum: np.ndarray
    count: int


def _angles_deg(rotations: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The angle of each ``rotations [K, 3, 3]`` to ``reference [3, 3]``, degrees."""
    cos = (np.einsum("kij,ij->k", rotations, reference) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@dataclass
class OffsetFit:
    """Sums of the least-squares offset fit; :meth:`add` frames, :meth:`merge` fits, :meth:`solve`.

    ``rejected`` counts the frames left out for a device beyond :data:`MAX_DEVICE_DISTANCE_M`;
    ``parts`` keeps each recording's sums, for :meth:`solve` to leave out an odd recording."""

    rotation_sum: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    translation_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))
    count: int = 0
    rejected: int = 0
    parts: list[_Part] = field(default_factory=list)

    def add(
        self, joint: tuple[Tensor, Tensor], device: tuple[Tensor, Tensor], source: str = ""
    ) -> None:
        """One recording's frames where both poses are known: ``(rotations [N, 3, 3], positions
        [N, 3])`` each; ``source`` names it in the log. Frames whose device is not within
        :data:`MAX_DEVICE_DISTANCE_M` of the joint (or not finite) are left out."""
        r_joint, p_joint = joint
        r_device, p_device = device
        distance = torch.linalg.vector_norm(p_device - p_joint, dim=-1)
        keep = (distance <= MAX_DEVICE_DISTANCE_M) & torch.isfinite(r_device).all(-1).all(-1)
        self.rejected += int((~keep).sum())
        r_joint, p_joint, r_device, p_device = (x[keep] for x in (*joint, *device))
        local = r_joint.transpose(-1, -2)
        rotation_sum = (local @ r_device).sum(0).numpy()
        translation_sum = (local @ (p_device - p_joint)[..., None])[..., 0].sum(0).numpy()
        self.rotation_sum += rotation_sum
        self.translation_sum += translation_sum
        self.count += len(r_joint)
        self.parts.append(_Part(source, rotation_sum, translation_sum, len(r_joint)))

    def merge(self, other: OffsetFit) -> None:
        self.rotation_sum += other.rotation_sum
        self.translation_sum += other.translation_sum
        self.count += other.count
        self.rejected += other.rejected
        self.parts.extend(other.parts)

    def outliers(self) -> list[tuple[_Part, str]]:
        """The recordings whose own offset is far from the others' (see the module doc), each
        with why; none with fewer than :data:`MIN_RECORDINGS_TO_COMPARE` recordings. The centre
        is robust: the median translation, and the rotation nearest the elementwise median of the
        recordings' rotations."""
        parts = [p for p in self.parts if p.count > 0]
        if len(parts) < MIN_RECORDINGS_TO_COMPARE:
            return []
        sums = _f64(np.stack([p.rotation_sum for p in parts]))
        rotations = roma.special_procrustes(sums).numpy()
        translations = np.stack([p.translation_sum / p.count for p in parts])
        centre = roma.special_procrustes(_f64(np.median(rotations, axis=0))).numpy()
        shifts = np.linalg.norm(translations - np.median(translations, axis=0), axis=1)
        turns = _angles_deg(rotations, centre)
        odd = (shifts > MAX_OFFSET_SPREAD_M) | (turns > MAX_OFFSET_SPREAD_DEG)
        return [
            (parts[i], f"{shifts[i]:.3g} m and {turns[i]:.3g} deg from the others' offset")
            for i in np.flatnonzero(odd)
        ]

    def solve(self) -> Offset:
        if self.count == 0:
            beyond = (
                f" ({self.rejected} frames with the device more than MAX_DEVICE_DISTANCE_M = "
                f"{MAX_DEVICE_DISTANCE_M:g} m from its joint left out)"
                if self.rejected
                else ""
            )
            raise ValueError(f"offset fit: no observed frame to estimate an offset from{beyond}")
        outliers = self.outliers()
        if not outliers:  # every recording agrees: the sums over all of them, as they are
            rotation = roma.special_procrustes(_f64(self.rotation_sum)).numpy()
            return Offset(rotation, self.translation_sum / self.count)
        for part, why in outliers:
            log.warning("offset fit leaves out %s: %s", part.source or "a recording", why)
        odd = {id(part) for part, _ in outliers}
        kept = [p for p in self.parts if id(p) not in odd]
        if not any(p.count for p in kept):
            raise ValueError("offset fit: the recordings disagree on the offset, none is typical")
        rotation_sum = np.sum([p.rotation_sum for p in kept], axis=0)
        translation_sum = np.sum([p.translation_sum for p in kept], axis=0)
        rotation = roma.special_procrustes(_f64(rotation_sum)).numpy()
        return Offset(rotation, translation_sum / sum(p.count for p in kept))


@dataclass
class Resampled:
    """A device resampled at frame times: ``rotation [T, 3, 3]``, ``position [T, 3]``, ``observed [T]``."""

    rotation: Tensor
    position: Tensor
    observed: np.ndarray


def resample(
    time: np.ndarray,
    rotation: Tensor,
    position: Tensor,
    frame_times: np.ndarray,
    max_gap: float,
    fill: str = "interpolate",
) -> Resampled:
    """Valid samples (``time`` increasing, poses float64) at ``frame_times``; see the module doc."""
    if fill not in FILL_MODES:
        raise ValueError(f"calibration.fill must be one of {FILL_MODES}, got {fill!r}")
    n = len(time)
    before = np.searchsorted(time, frame_times, side="right") - 1  # last sample at or before
    after = np.searchsorted(time, frame_times, side="left")  # first sample at or after
    has_before, has_after = before >= 0, after < n
    lo = np.where(has_before, before, np.minimum(after, n - 1))
    hi = np.where(has_after, after, lo)
    span = time[hi] - time[lo]
    observed = has_before & has_after & (span <= max_gap)
    weight = np.divide(frame_times - time[lo], span, out=np.zeros_like(span), where=span > 0)
    if fill == "hold":
        weight = np.where(observed, weight, 0.0)
    w = torch.from_numpy(weight)
    lo_t, hi_t = torch.from_numpy(lo), torch.from_numpy(hi)
    r_lo, p_lo = rotation[lo_t], position[lo_t]
    step = rotmat_to_axis_angle(relative_rotation(r_lo, rotation[hi_t]))
    slerped = r_lo @ axis_angle_to_rotmat(w[:, None] * step)
    return Resampled(slerped, p_lo + w[:, None] * (position[hi_t] - p_lo), observed)


@dataclass(frozen=True)
class CalibrationConfig:
    """``data.calibration``. ``offsets``: ``train`` (one fit over the training split), ``sequence``
    (each sequence fitted on its own ground truth) or ``fixed`` (``fixed``: per-device
    ``{translation, rotation_deg}``, identity when absent). ``max_gap`` s, ``fill``: see above."""

    offsets: str = "train"
    fixed: Mapping[str, Any] | None = None
    max_gap: float = 0.05
    fill: str = "interpolate"

    def __post_init__(self) -> None:
        if self.offsets not in OFFSET_MODES:
            raise ValueError(
                f"calibration.offsets must be one of {OFFSET_MODES}, got {self.offsets!r}"
            )
        if self.fill not in FILL_MODES:
            raise ValueError(f"calibration.fill must be one of {FILL_MODES}, got {self.fill!r}")
        if not self.max_gap > 0:
            raise ValueError(f"calibration.max_gap must be > 0 s, got {self.max_gap}")

    def fixed_offsets(self) -> dict[str, Offset]:
        fixed = dict(self.fixed or {})
        unknown = set(fixed) - set(DEVICE_JOINTS)
        if unknown:
            raise ValueError(f"calibration.fixed: unknown devices {sorted(unknown)}")
        return {device: Offset.of(fixed.get(device)) for device in DEVICE_JOINTS}


def _devices(tracked: tuple[int, ...]) -> list[str]:
    missing = [j for j in tracked if j not in JOINT_DEVICES]
    if missing:
        raise ValueError(
            f"tracked joints {missing} have no device; devices track {dict(JOINT_DEVICES)}"
        )
    return [JOINT_DEVICES[j] for j in tracked]


def _frames(seq: DeviceSequence, skeleton: Skeleton):
    """The body at 60 fps, its frame times, and FK ``(global rotations, positions)`` of every joint."""
    body = seq.body.at_60fps()
    local = axis_angle_to_rotmat(_f64(body.poses))
    return body, seq.gt_time[:: body.stride], skeleton.forward_kinematics(local, _f64(body.trans))


def _observed(seq: DeviceSequence, device: str) -> tuple[np.ndarray, Tensor, Tensor]:
    stream = seq.devices[device]
    keep = stream.valid
    return stream.time[keep], _f64(stream.rotation[keep]), _f64(stream.position[keep])


def fit_offsets(
    seq: DeviceSequence, skeleton: Skeleton, tracked: tuple[int, ...], config: CalibrationConfig
) -> dict[str, OffsetFit]:
    """Least-squares sums of each tracked device against the body, on its observed frames."""
    _, times, (global_rot, positions) = _frames(seq, skeleton)
    fits = {}
    for joint, device in zip(tracked, _devices(tracked), strict=True):
        at = resample(*_observed(seq, device), times, config.max_gap, config.fill)
        keep = torch.from_numpy(at.observed)
        fits[device] = OffsetFit()
        fits[device].add(
            (global_rot[keep, joint], positions[keep, joint]),
            (at.rotation[keep], at.position[keep]),
            seq.path,
        )
    return fits


def device_features(
    seq: DeviceSequence,
    skeleton: Skeleton,
    tracked: tuple[int, ...],
    config: CalibrationConfig,
    offsets: Mapping[str, Offset] | None = None,
) -> MotionFeatures:
    """The features of a device recording, ``tracker_mask [T, J]`` included (see the module doc).

    ``offsets`` (per device) come from a training-split fit or ``config.fixed``; None fits this
    sequence (``config.offsets == "sequence"``).
    """
    body, times, _ = _frames(seq, skeleton)
    if offsets is None:
        offsets = {d: fit.solve() for d, fit in fit_offsets(seq, skeleton, tracked, config).items()}
    rotations, positions, observed = [], [], []
    for device in _devices(tracked):
        time, rotation, position = _observed(seq, device)
        at = resample(
            time, *offsets[device].detach(rotation, position), times, config.max_gap, config.fill
        )
        rotations.append(at.rotation)
        positions.append(at.position)
        observed.append(at.observed)
    trackers = tracker_features(torch.stack(rotations, 1), torch.stack(positions, 1))
    features = compute_features(body.poses, body.trans, skeleton, tracked)
    mask = torch.from_numpy(np.stack(observed, axis=1)[1:]).to(trackers)  # frame 0 is dropped
    # The models condition on the mask as a 19th value per tracker (data.tracker_dim: 19).
    trackers = with_mask({"trackers": trackers, "tracker_mask": mask}, TRACKER_DIM + 1)
    return replace(
        features,
        trackers=trackers.numpy().astype(np.float32),
        tracker_mask=mask.numpy().astype(np.float32),
    )


@dataclass(frozen=True)
class DeviceReader:
    """What ``prepare`` runs on each file of a device source (pickles to the workers).

    ``offsets``: per device ``Offset.config()`` values, or None to fit every sequence itself.
    """

    adapter: str = "open"
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    offsets: Mapping[str, Mapping[str, list[float]]] | None = None

    @property
    def key(self) -> dict[str, Any]:
        """What the store depends on besides the files (the store path hashes it)."""
        return {
            "adapter": self.adapter,
            "calibration": vars(self.calibration),
            "offsets": self.offsets,
        }

    def __call__(
        self, path: Path, data: bytes, skeleton: Skeleton, tracked: tuple[int, ...]
    ) -> tuple[MotionFeatures, dict[str, Any]]:
        seq = get_adapter(self.adapter).read(path, data)
        offsets = (
            None if self.offsets is None else {d: Offset.of(o) for d, o in self.offsets.items()}
        )
        try:
            features = device_features(seq, skeleton, tracked, self.calibration, offsets)
        except ValueError as err:  # e.g. no observed frame to fit a device's offset on
            raise SequenceError(path, str(err)) from err
        observed = {
            d: float(m)
            for d, m in zip(_devices(tracked), features.tracker_mask.mean(0), strict=True)
        }
        meta = {
            "source_fps": seq.body.source_fps,
            "stride": seq.body.at_60fps().stride,
            "observed": observed,
        }
        return features, meta
