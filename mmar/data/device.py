"""Device-tracked sequences (GORP-style VR data): the open format, its adapters, the mask input.

A VR device does not report the body's joints. Controllers are held in the palm, the headset sits in
front of the head, and each device samples at its own irregular rate with tracking losses. This
module fixes one open format for such a recording; :mod:`mmar.data.calibration` turns it into the
60 fps tracker features the models read, plus a ``tracker_mask``.

The open format: one ``.npz`` per sequence (``allow_pickle=False``; :func:`save_device_sequence`)::

    for each device d in DEVICES = (head, left, right):
      <d>_time         (N_d,)    float   seconds, strictly increasing, the ground truth's clock
      <d>_position     (N_d, 3)  float   metres, in the ground truth's world (AMASS: Z-up, right-handed)
      <d>_orientation  (N_d, 4)  float   unit quaternion (x, y, z, w): device frame -> world
      <d>_valid        (N_d,)    bool    False where tracking was lost; the pose there is ignored
                                          (any value, NaN included)
      <d>_kind         ()        str     head: "headset"; left/right: "controller" or "hand"
    ground truth, the AMASS SMPL+H G layout (so the file is also an AMASS motion file):
      poses (N, 156) axis-angle, trans (N, 3) metres, mocap_framerate (), gender (), betas (16,)
      gt_time (N,)   optional: each ground-truth frame's time in seconds on the device clock;
                     default i / mocap_framerate

Without the ground truth (no ``poses``/``trans``) the file is a *tracker recording*, what a headset
alone produces: :func:`mmar.data.recording.load_recording` reads its devices as trackers (``kind``
is not needed there) and ``TrackerRecording.at_fps(..., offsets=...)`` removes the calibration
offsets (:class:`mmar.data.calibration.Offset`, per device). Preparation (training and evaluation
data) needs the body, so :func:`load_device_sequence` refuses such a file and says so.

Writing an adapter for a release (GORP, whose files are not public yet). An adapter is a class
with ``read(path, data=None) -> DeviceSequence`` registered with :func:`register_adapter` (or named
as ``"package.module:Class"`` in ``data.adapter``); it must deliver exactly the above:

- *One world* for devices and body, Z-up and right-handed as AMASS. Quest's OpenXR space is Y-up,
  right-handed, -Z forward: use ``to_world(..., OPENXR_TO_AMASS)``. Unity (most Quest games) is
  Y-up *left-handed*: ``UNITY_TO_AMASS``. OptiTrack's Motive exports Y-up right-handed by default.
  If the release gives the two worlds separately, the adapter applies its registration.
- *Metres and seconds on one clock* (device timestamps and ``gt_time``); rotations as device
  frame -> world. The device's own axes may be anything fixed: the calibration's rigid offsets
  absorb them (``data.calibration.offsets``: estimated from the ground truth, or given).
- *Raw device poses*: no offset removal, resampling or gap filling (calibration does them), and
  ``valid`` False for every lost sample instead of a made-up pose.
- *The body as SMPL-H parameters in AMASS's layout*; ``kind`` says controller or hand tracking.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import roma
import torch
from torch import Tensor

from mmar.data.amass import (
    POSITION,
    AmassSequence,
    SequenceError,
    check_real,
    check_values,
    load_sequence,
)
from mmar.layout import TRACKER_DIM
from mmar.utils import NpzError, atomic_write, read_npz

DEVICES = ("head", "left", "right")
KINDS = {"head": ("headset",), "left": ("controller", "hand"), "right": ("controller", "hand")}
DEVICE_JOINTS = {"head": 15, "left": 20, "right": 21}  # the SMPL joint each device stands for
QUAT_TOLERANCE = 1e-2  # |q| may be off by this much (float32 exports); it is renormalised

# Change of basis into AMASS's Z-up right-handed world (see ``to_world``).
OPENXR_TO_AMASS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
UNITY_TO_AMASS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


@dataclass
class DeviceStream:
    """One device's samples as recorded: ``time [N]`` s, ``rotation [N, 3, 3]`` (device -> world),
    ``position [N, 3]`` m (float64), ``valid [N]`` bool and the ``kind`` of device. The pose of a
    sample that is not valid means nothing (as read: identity and NaN)."""

    time: np.ndarray
    rotation: np.ndarray
    position: np.ndarray
    valid: np.ndarray
    kind: str

    def __len__(self) -> int:
        return len(self.time)


@dataclass
class DeviceSequence:
    """A recording: ``devices`` keyed by :data:`DEVICES`, the ground-truth ``body`` (as read, at
    its own rate) and ``gt_time [N]``, the time of each of its frames on the devices' clock."""

    path: str
    devices: dict[str, DeviceStream]
    body: AmassSequence
    gt_time: np.ndarray


def to_world(
    rotation: np.ndarray, position: np.ndarray, basis: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Re-express poses ``[N, 3, 3]``, ``[N, 3]`` given in another world: ``p' = S p``,
    ``R' = S R S^T``. With a reflection ``S`` (left-handed source) ``R'`` is still a rotation."""
    return basis @ rotation @ basis.T, position @ basis.T


def _increasing(time: np.ndarray) -> bool:
    return bool(np.isfinite(time).all() and (np.diff(time) > 0).all())


def stream_samples(
    path: Path,
    what: str,
    keys: Mapping[str, str],
    arrays: Mapping[str, np.ndarray],
    error: type[SequenceError] = SequenceError,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate one stream's raw ``time``, ``position``, ``orientation`` (xyzw) and ``valid``.

    ``keys`` names each of them as the file does (for the messages), ``what`` the stream ("the left
    device"); problems raise ``error(path, problem)``. Returns float64 ``time [N]``, ``rotation
    [N, 3, 3]`` (identity where not valid) and ``position [N, 3]``. Tracker recordings
    (:mod:`mmar.data.recording`) share these checks. A valid sample's position must be finite as
    float32 (the store's dtype) and within :data:`mmar.data.amass.MAX_POSITION_M` of the origin;
    what a sample that is not valid holds is ignored.
    """
    time, position, quat, valid = (arrays[f] for f in ("time", "position", "orientation", "valid"))
    for name in ("time", "position", "orientation"):
        check_real(path, keys[name], arrays[name], error)
    if time.ndim != 1:
        raise error(path, f"{keys['time']} must be (N,), got {time.shape}")
    n = len(time)
    expected = {"position": (n, 3), "orientation": (n, 4), "valid": (n,)}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise error(
                path,
                f"{keys[name]} must be {shape} (N = len({keys['time']})), got {arrays[name].shape}",
            )
    if valid.dtype != np.bool_:
        raise error(path, f"{keys['valid']} has dtype {valid.dtype}, expected bool")
    if not valid.any():
        raise error(path, f"{what} has no valid sample")
    if not _increasing(time):
        raise error(path, f"{keys['time']} must be finite and strictly increasing")
    pose = np.concatenate([position, quat], axis=1)[valid]
    if not np.isfinite(pose).all():
        sample = int(np.flatnonzero(valid)[np.argmax(~np.isfinite(pose).all(axis=1))])
        raise error(path, f"{what} has NaN/Inf in a valid sample (first at sample {sample})")
    check_values(
        path, keys["position"], position[valid], POSITION, error, np.flatnonzero(valid), "sample"
    )
    norm = np.linalg.norm(quat[valid], axis=1)
    if (np.abs(norm - 1) > QUAT_TOLERANCE).any():
        sample = int(np.flatnonzero(valid)[np.argmax(np.abs(norm - 1))])
        raise error(path, f"{keys['orientation']}[{sample}] is not a unit quaternion")
    rotation = np.tile(np.eye(3), (n, 1, 1))
    unit = torch.from_numpy(quat[valid] / norm[:, None]).to(torch.float64)
    rotation[valid] = roma.unitquat_to_rotmat(unit).numpy()
    return time.astype(np.float64), rotation, position.astype(np.float64)


def _device_arrays(path: Path, arrays: Mapping[str, np.ndarray], device: str) -> DeviceStream:
    keys = {f: f"{device}_{f}" for f in ("time", "position", "orientation", "valid", "kind")}
    for key in keys.values():
        if key not in arrays:
            raise SequenceError(path, f"missing key {key!r}: not a device file (mmar.data.device)")
    kind = arrays[keys["kind"]].reshape(-1)[0].item() if arrays[keys["kind"]].size else ""
    kind = kind.decode("utf-8", errors="replace") if isinstance(kind, bytes) else str(kind)
    if kind not in KINDS[device]:
        raise SequenceError(
            path, f"{keys['kind']}={kind!r}; a {device} device is one of {KINDS[device]}"
        )
    samples = {f: arrays[key] for f, key in keys.items()}
    time, rotation, position = stream_samples(path, f"the {device} device", keys, samples)
    return DeviceStream(time, rotation, position, samples["valid"], kind)


def load_device_sequence(path: str | Path, data: bytes | None = None) -> DeviceSequence:
    """Read and validate one open-format file; every problem raises :class:`SequenceError`."""
    path = Path(path)
    if data is None and not path.is_file():
        raise SequenceError(path, "no such file")
    try:
        arrays = read_npz(path if data is None else data)
    except NpzError as err:
        raise SequenceError(path, str(err)) from err
    missing = [key for key in ("poses", "trans") if key not in arrays]
    if missing:
        raise SequenceError(
            path,
            f"no ground-truth body (missing {', '.join(missing)}): a tracker recording, which "
            "mmar.data.recording.load_recording reads; training and evaluation data need the body",
        )
    body = load_sequence(path, data)  # the ground truth is an AMASS motion: same checks
    devices = {device: _device_arrays(path, arrays, device) for device in DEVICES}
    frames = len(body.poses)
    gt_time = arrays.get("gt_time", np.arange(frames) / body.source_fps)
    check_real(path, "gt_time", gt_time)
    if gt_time.shape != (frames,) or not _increasing(gt_time):
        raise SequenceError(path, f"gt_time must be ({frames},) finite and strictly increasing")
    return DeviceSequence(str(path), devices, body, gt_time.astype(np.float64))


def save_device_sequence(path: str | Path, seq: DeviceSequence) -> None:
    """Write ``seq`` in the open format, atomically; the body's hands are written as zeros."""
    body = seq.body
    poses = np.zeros((len(body.poses), 156))
    poses[:, : body.poses[0].size] = body.poses.reshape(len(body.poses), -1)
    arrays = {
        "poses": poses, "trans": body.trans, "mocap_framerate": np.float64(body.source_fps),
        "gender": np.array(body.gender), "betas": body.betas, "gt_time": seq.gt_time,
    }  # fmt: skip
    for device in DEVICES:
        stream = seq.devices[device]
        lost = ~stream.valid[:, None]
        quat = roma.rotmat_to_unitquat(torch.from_numpy(stream.rotation)).numpy()
        arrays.update({
            f"{device}_time": stream.time,
            f"{device}_position": np.where(lost, np.nan, stream.position),
            f"{device}_orientation": np.where(lost, np.nan, quat),  # a lost sample has no pose
            f"{device}_valid": stream.valid,
            f"{device}_kind": np.array(stream.kind),
        })  # fmt: skip
    with atomic_write(path) as tmp, open(tmp, "wb") as handle:
        np.savez(handle, **arrays)


class DeviceAdapter(Protocol):
    """Turns one file of a release into a :class:`DeviceSequence` (see the module docstring)."""

    def read(self, path: Path, data: bytes | None = None) -> DeviceSequence: ...


ADAPTERS: dict[str, Callable[[], DeviceAdapter]] = {}


def register_adapter(name: str) -> Callable[[type], type]:
    def register(cls: type) -> type:
        ADAPTERS[name] = cls
        return cls

    return register


def get_adapter(name: str) -> DeviceAdapter:
    """A registered adapter by name, or any class given as ``"package.module:Class"``."""
    if name in ADAPTERS:
        return ADAPTERS[name]()
    if ":" in name:
        module, _, attr = name.partition(":")
        try:
            return getattr(importlib.import_module(module), attr)()
        except (ImportError, AttributeError) as err:
            raise ValueError(f"data.adapter={name!r}: cannot import it ({err})") from err
    raise ValueError(
        f"data.adapter={name!r} unknown; registered: {', '.join(ADAPTERS)} (or module:Class)"
    )


@register_adapter("open")
class OpenFormatAdapter:
    """The open format itself (what ``data=gorp_sim`` writes)."""

    def read(self, path: Path, data: bytes | None = None) -> DeviceSequence:
        return load_device_sequence(path, data)


def with_mask(batch: Mapping[str, Tensor], tracker_dim: int = TRACKER_DIM) -> Tensor:
    """Tracker features ``[..., J, tracker_dim]``: ``trackers`` as they are (18), or with
    ``tracker_mask`` appended as a 19th value per tracker. Device sources store their trackers this
    way at preparation (``data.tracker_dim: 19``), so every model and loss reads the mask with no
    special path; a 19-wide model given clean motion (no mask) reads it as fully observed. Trackers
    already ``tracker_dim`` wide pass as they are."""
    trackers = batch["trackers"]
    if trackers.shape[-1] == tracker_dim:
        return trackers
    if tracker_dim != TRACKER_DIM + 1:
        raise ValueError(
            f"tracker_dim must be {TRACKER_DIM} or {TRACKER_DIM + 1} (with the mask), got {tracker_dim}"
        )
    mask = batch.get("tracker_mask")
    if mask is None:
        mask = torch.ones(trackers.shape[:-1], dtype=trackers.dtype, device=trackers.device)
    if mask.shape != trackers.shape[:-1]:
        raise ValueError(
            f"tracker_mask {list(mask.shape)} does not match trackers {list(trackers.shape)}"
        )
    return torch.cat([trackers, mask.to(trackers)[..., None]], dim=-1)
