"""Tracker recordings: what a VR headset produces (tracker poses, no body), as model inputs.

Training and evaluation data carry the ground-truth body; a live session or a headset capture
does not. This module fixes a small format for tracker poses alone (docs/conventions.md, "Tracker
recordings"), reads it from ``.npz`` or ``.csv`` at any rate, resamples it to the model's frame
rate with the device calibration's :func:`~mmar.data.calibration.resample`, and computes the
tracker features with the same :func:`~mmar.data.features.tracker_features` preparation uses, so
a recording extracted from a body (:func:`recording_from_body`) gives exactly that body's features.

Trackers are named :data:`TRACKERS` and stand for the SMPL joints of :data:`TRACKER_JOINTS`. Poses
are in AMASS's world (Z-up, right-handed, metres, seconds), rotations joint frame -> world. A raw
device's poses (the open device format without its body, :mod:`mmar.data.device`) are the joint's
once its calibration offset is removed: ``at_fps(..., offsets=...)``.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import roma
import torch
from torch import Tensor

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.body.skeleton import NUM_JOINTS, Skeleton
from mmar.data.amass import SequenceError
from mmar.data.calibration import Offset, resample
from mmar.data.device import stream_samples
from mmar.data.features import head_transform, tracker_features
from mmar.layout import HEAD
from mmar.utils import NpzError, atomic_write, read_npz

TRACKER_JOINTS = {"pelvis": 0, "head": 15, "left": 20, "right": 21}  # S2 adds the pelvis
TRACKERS = tuple(TRACKER_JOINTS)
CSV_POSE = ("px", "py", "pz", "qx", "qy", "qz", "qw")  # per tracker: position (m), quaternion xyzw
MIN_SAMPLES = 2  # a tracker needs two valid samples to span any time


class RecordingError(SequenceError):
    """A recording that cannot be used; ``str(err)`` is ``"<file>: <problem>"`` (batch jobs skip it)."""


@dataclass
class TrackerStream:
    """One tracker as recorded: ``time [N]`` s, ``rotation [N, 3, 3]`` (joint -> world) and
    ``position [N, 3]`` m (float64), ``valid [N]`` bool; the pose of a sample not valid means nothing."""

    time: np.ndarray
    rotation: np.ndarray
    position: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.time)

    def observed(self) -> tuple[np.ndarray, Tensor, Tensor]:
        """The valid samples: ``(time, rotation, position)``, poses as float64 tensors."""
        rotation = torch.as_tensor(self.rotation[self.valid], dtype=torch.float64)
        position = torch.as_tensor(self.position[self.valid], dtype=torch.float64)
        return self.time[self.valid], rotation, position


@dataclass
class TrackerPoses:
    """Trackers at frame times: ``rotation [T, J, 3, 3]`` and ``position [T, J, 3]`` (float64
    torch tensors, what the feature functions take), ``observed [T, J]`` bool and ``times [T]`` s
    (numpy, as :class:`~mmar.data.calibration.Resampled`), for the SMPL ``joints`` in order."""

    rotation: Tensor
    position: Tensor
    observed: np.ndarray
    times: np.ndarray
    joints: tuple[int, ...]

    def __len__(self) -> int:
        return len(self.times)


@dataclass
class TrackerRecording:
    """A recording: ``streams`` keyed by tracker name (a subset of :data:`TRACKERS`), each on its
    own clock; ``path`` names it in errors."""

    path: str
    streams: dict[str, TrackerStream]

    def __post_init__(self) -> None:
        unknown = set(self.streams) - set(TRACKERS)
        if unknown or not self.streams:
            raise ValueError(
                f"{self.path}: trackers must be some of {TRACKERS}, got {sorted(self.streams)}"
            )

    @property
    def source_fps(self) -> float:
        """The median sample rate over all trackers (Hz)."""
        steps = np.concatenate([np.diff(s.time) for s in self.streams.values()])
        return float(1.0 / np.median(steps))

    def at_fps(
        self,
        tracked_joints: tuple[int, ...],
        fps: float = 60.0,
        offsets: Mapping[str, Offset] | None = None,
        max_gap: float = 0.05,
        fill: str = "interpolate",
    ) -> TrackerPoses:
        """The trackers of ``tracked_joints`` at ``t0 + k / fps``, over the span where all of them
        have valid samples (``t0`` the latest first one), each with its ``offsets[name]`` (device
        pose in the joint's frame) removed first; ``max_gap`` and ``fill`` as in calibration."""
        if not fps > 0 or not max_gap > 0:
            raise ValueError(f"fps and max_gap must be > 0, got {fps} and {max_gap}")
        offsets = dict(offsets or {})
        if set(offsets) - set(TRACKERS):
            raise ValueError(f"offsets: unknown trackers {sorted(set(offsets) - set(TRACKERS))}")
        samples = {name: self.streams[name].observed() for name in self._names(tracked_joints)}
        start = max(time[0] for time, _, _ in samples.values())
        end = min(time[-1] for time, _, _ in samples.values())
        count = int(np.floor((end - start) * fps + 1e-9)) + 1 if end > start else 0
        if count < 2:
            raise RecordingError(
                self.path,
                f"trackers {', '.join(samples)} overlap for {max(end - start, 0.0):.4f} s, "
                f"less than two frames at {fps:g} fps",
            )
        # Rounding must not push the last frame past the last sample (it would count as unobserved).
        times = np.minimum(start + np.arange(count) / fps, end)
        rotations, positions, observed = [], [], []
        for name, (time, rotation, position) in samples.items():
            if name in offsets:
                rotation, position = offsets[name].detach(rotation, position)
            at = resample(time, rotation, position, times, max_gap, fill)
            rotations.append(at.rotation)
            positions.append(at.position)
            observed.append(at.observed)
        return TrackerPoses(
            torch.stack(rotations, 1),
            torch.stack(positions, 1),
            np.stack(observed, 1),
            times,
            tuple(tracked_joints),
        )

    def _names(self, tracked_joints: tuple[int, ...]) -> list[str]:
        by_joint = {joint: name for name, joint in TRACKER_JOINTS.items()}
        names = []
        for joint in tracked_joints:
            if joint not in by_joint:
                raise ValueError(f"joint {joint} has no tracker; trackers are {TRACKER_JOINTS}")
            if by_joint[joint] not in self.streams:
                raise RecordingError(
                    self.path,
                    f"no {by_joint[joint]!r} tracker (joint {joint}), which tracked joints "
                    f"{tuple(tracked_joints)} need; it has {', '.join(self.streams)}",
                )
            names.append(by_joint[joint])
        return names


def tracker_names(joints: tuple[int, ...]) -> tuple[str, ...]:
    """The trackers that stand for ``joints`` (e.g. ``(15, 20, 21)`` -> head, left, right)."""
    by_joint = {joint: name for name, joint in TRACKER_JOINTS.items()}
    unknown = [j for j in joints if j not in by_joint]
    if unknown:
        raise ValueError(f"joints {unknown} have no tracker; trackers are {TRACKER_JOINTS}")
    return tuple(by_joint[j] for j in joints)


def pose_features(poses: TrackerPoses) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(trackers [T-1, J, 18], head [T-1, 4, 4], mask [T-1, J])`` float32, as preparation's
    ``trackers``, ``head`` and ``tracker_mask`` (frame 0 dropped, it has no velocity)."""
    if HEAD not in poses.joints:
        raise ValueError(
            f"pose_features: the head (joint {HEAD}) places the body and must be among the "
            f"trackers, got joints {poses.joints}"
        )
    trackers = tracker_features(poses.rotation, poses.position)
    # head_transform reads joint HEAD of an all-joint array: fill every slot up to it with the head.
    at_head = [poses.joints.index(HEAD)] * (HEAD + 1)
    head = head_transform(poses.rotation[1:, at_head], poses.position[1:, at_head])
    mask = poses.observed[1:].astype(np.float32)
    return trackers.numpy().astype(np.float32), head.numpy().astype(np.float32), mask


def recording_from_body(
    poses: np.ndarray,
    trans: np.ndarray,
    fps: float,
    skeleton: Skeleton,
    trackers: tuple[str, ...] = ("head", "left", "right"),
) -> TrackerRecording:
    """The tracked joints of an AMASS body (``poses [N, 22, 3]`` axis-angle or AMASS's flat
    ``[N, 66+]``, ``trans [N, 3]``) by FK, sampled at its frame times ``i / fps``."""
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    unknown = [name for name in trackers if name not in TRACKER_JOINTS]
    if unknown:
        raise ValueError(f"unknown trackers {unknown}; trackers are {TRACKER_JOINTS}")
    trans = np.asarray(trans, dtype=np.float64)
    aa = np.asarray(poses, dtype=np.float64).reshape(len(trans), -1)[:, : 3 * NUM_JOINTS]
    local = axis_angle_to_rotmat(torch.from_numpy(aa.reshape(len(trans), NUM_JOINTS, 3)))
    global_rot, positions = skeleton.forward_kinematics(local, torch.from_numpy(trans))
    time = np.arange(len(trans)) / fps
    streams = {
        name: TrackerStream(
            time,
            global_rot[:, TRACKER_JOINTS[name]].numpy(),
            positions[:, TRACKER_JOINTS[name]].numpy(),
            np.ones(len(time), dtype=bool),
        )
        for name in trackers
    }
    return TrackerRecording("<body>", streams)


# --- files --------------------------------------------------------------------------------------


def load_recording(path: str | Path) -> TrackerRecording:
    """Read and validate a ``.npz`` or ``.csv`` recording; every problem raises :class:`RecordingError`."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(path, "no such file")
    readers = {".npz": _npz_streams, ".csv": _csv_streams}
    if path.suffix.lower() not in readers:
        raise RecordingError(path, "unknown recording format (expected .npz or .csv)")
    return TrackerRecording(str(path), readers[path.suffix.lower()](path))


def _stream(
    path: Path, name: str, keys: Mapping[str, str], samples: Mapping[str, np.ndarray]
) -> TrackerStream:
    what = f"the {name} tracker"
    time, rotation, position = stream_samples(path, what, keys, samples, RecordingError)
    valid = samples["valid"]
    if valid.sum() < MIN_SAMPLES:
        raise RecordingError(
            path, f"{what} has {valid.sum()} valid sample; at least {MIN_SAMPLES} are needed"
        )
    return TrackerStream(time, rotation, position, valid)


def _npz_streams(path: Path) -> dict[str, TrackerStream]:
    try:
        arrays = read_npz(path)
    except NpzError as err:
        raise RecordingError(path, str(err)) from err
    names = [t for t in TRACKERS if any(key.startswith(f"{t}_") for key in arrays)]
    if not names:
        raise RecordingError(
            path,
            f"no tracker: expected <t>_position and <t>_orientation for t in {TRACKERS} "
            f"(found {sorted(arrays)})",
        )
    streams = {}
    for name in names:
        keys = {f: f"{name}_{f}" for f in ("time", "position", "orientation", "valid")}
        if keys["time"] not in arrays:
            keys["time"] = "time"  # the shared clock
        for field in ("time", "position", "orientation"):
            if keys[field] not in arrays:
                alternative = " (or a shared 'time')" if field == "time" else ""
                raise RecordingError(path, f"missing key {f'{name}_{field}'!r}{alternative}")
        samples = {f: arrays[key] for f, key in keys.items() if key in arrays}
        samples.setdefault("valid", np.ones(samples["time"].shape[:1], dtype=bool))
        streams[name] = _stream(path, name, keys, samples)
    return streams


def _csv_table(path: Path) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """The header, the cells as floats (NaN where empty), the mask of empty cells and each data
    row's line number."""
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            reader = csv.reader(handle)
            lines = [(reader.line_num, row) for row in reader if any(c.strip() for c in row)]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise RecordingError(path, f"not a readable CSV file ({err})") from err
    if not lines:
        raise RecordingError(path, "empty file (a header row is needed)")
    header = [cell.strip() for cell in lines[0][1]]
    values = np.full((len(lines) - 1, len(header)), np.nan)
    empty = np.zeros(values.shape, dtype=bool)
    for i, (line, row) in enumerate(lines[1:]):
        if len(row) != len(header):
            raise RecordingError(
                path, f"line {line} has {len(row)} cells, the header {len(header)}"
            )
        for j, cell in enumerate(row):
            empty[i, j] = not cell.strip()
            try:
                values[i, j] = np.nan if empty[i, j] else float(cell)
            except ValueError:
                raise RecordingError(
                    path, f"line {line}, column {header[j]}: {cell!r} is not a number"
                ) from None
    return header, values, empty, np.array([n for n, _ in lines[1:]])


def _csv_streams(path: Path) -> dict[str, TrackerStream]:
    header, values, empty, line = _csv_table(path)
    expected = {"time"} | {f"{t}_{f}" for t in TRACKERS for f in (*CSV_POSE, "valid")}
    unknown = [c for c in header if c not in expected]
    names = [t for t in TRACKERS if any(c.startswith(f"{t}_") for c in header)]
    if unknown or len(set(header)) != len(header) or "time" not in header or not names:
        raise RecordingError(
            path,
            f"bad header {header}: columns are 'time' and, per tracker t in {TRACKERS}, "
            f"{', '.join(f't_{f}' for f in CSV_POSE)} (optional t_valid), each once"
            + (f"; unknown: {unknown}" if unknown else ""),
        )
    column = {name: j for j, name in enumerate(header)}
    if empty[:, column["time"]].any():
        raise RecordingError(path, f"line {line[np.argmax(empty[:, column['time']])]} has no time")
    streams = {}
    for name in names:
        pose = [f"{name}_{f}" for f in CSV_POSE]
        missing = [c for c in pose if c not in column]
        if missing:
            raise RecordingError(path, f"missing columns {missing} of the {name} tracker")
        cols = [column[c] for c in pose]
        tracked = ~empty[:, cols].any(axis=1)  # an empty cell: not tracked at that row
        valid = tracked
        if f"{name}_valid" in column:
            flag = values[:, column[f"{name}_valid"]]
            if not np.isin(flag, (0.0, 1.0)).all():
                raise RecordingError(path, f"{name}_valid must be 0 or 1 on every row")
            if (flag.astype(bool) & ~tracked).any():
                at = line[np.argmax(flag.astype(bool) & ~tracked)]
                raise RecordingError(path, f"line {at}: {name}_valid is 1 but pose cells are empty")
            valid = flag.astype(bool)
        keys = {
            "time": "time",
            "position": f"{name}_px..pz",
            "orientation": f"{name}_qx..qw",  # [i]: the i-th data row
            "valid": f"{name}_valid",
        }
        samples = {
            "time": values[:, column["time"]],
            "position": values[:, cols[:3]],
            "orientation": values[:, cols[3:]],
            "valid": valid,
        }
        streams[name] = _stream(path, name, keys, samples)
    return streams


def _quaternions(stream: TrackerStream) -> tuple[np.ndarray, np.ndarray]:
    """Position and quaternion (xyzw) per sample, NaN where not valid (a lost sample has no pose)."""
    quat = roma.rotmat_to_unitquat(torch.from_numpy(stream.rotation)).numpy()
    lost = ~stream.valid[:, None]
    return np.where(lost, np.nan, stream.position), np.where(lost, np.nan, quat)


def _shared_clock(recording: TrackerRecording) -> np.ndarray | None:
    clocks = [stream.time for stream in recording.streams.values()]
    return clocks[0] if all(np.array_equal(c, clocks[0]) for c in clocks) else None


def save_recording(path: str | Path, recording: TrackerRecording) -> None:
    """Write ``recording`` as ``.npz``, atomically: one ``time`` when all clocks are equal, else
    ``<t>_time`` per tracker."""
    clock = _shared_clock(recording)
    arrays = {} if clock is None else {"time": clock}
    for name, stream in recording.streams.items():
        position, quat = _quaternions(stream)
        if clock is None:
            arrays[f"{name}_time"] = stream.time
        arrays.update({
            f"{name}_position": position,
            f"{name}_orientation": quat,
            f"{name}_valid": stream.valid,
        })  # fmt: skip
    with atomic_write(path) as tmp, open(tmp, "wb") as handle:
        np.savez(handle, **arrays)


def save_recording_csv(path: str | Path, recording: TrackerRecording) -> None:
    """Write ``recording`` as ``.csv``, atomically (shortest exact decimals; a lost sample's cells
    empty). A CSV has one clock: recordings whose trackers have their own are written as npz."""
    clock = _shared_clock(recording)
    if clock is None:
        raise ValueError(
            f"{path}: the trackers of {recording.path} have different clocks; a CSV recording has "
            "one (save_recording writes them as npz)"
        )
    header = ["time"] + [f"{name}_{f}" for name in recording.streams for f in CSV_POSE]
    columns = [clock[:, None]]
    for stream in recording.streams.values():
        columns.extend(_quaternions(stream))
    rows = [["" if np.isnan(v) else repr(v) for v in row] for row in np.hstack(columns).tolist()]
    with atomic_write(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)
