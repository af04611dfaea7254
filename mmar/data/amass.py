"""Read and validate one AMASS motion file (SMPL+H G or SMPL-X G ``.npz``), without unpickling.

Every problem with a file raises :class:`SequenceError`, whose message names the file and the
problem, so a batch job can list failures and go on.

Values. The store holds float32 (:mod:`mmar.data.store`), so every array is checked after that
conversion (:func:`check_values`): ``1e200`` is finite in float64 and Inf in the store. Values must
also be physically possible. The bounds (one place, shared by the BVH, device and recording
readers) are far beyond any real capture and well inside float32's precise range:

- :data:`MAX_POSITION_M` = 1000 m for any translation or position. AMASS captures span a few metres
  and VR play spaces tens; 1 km is absurd for one take of one body. float32 still resolves 0.06 mm
  there, so nothing below the bound loses precision in the store.
- :data:`MAX_ANGLE_RAD` = 1000 rad for an axis-angle magnitude (~159 turns). Axis-angle is 2 pi
  periodic and AMASS files may store angles unwrapped (past pi, e.g. a root that keeps spinning),
  so the bound is not pi but a value no capture reaches by turning; float32 still resolves 6e-5
  rad (0.003 deg) there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mmar.body.skeleton import NUM_JOINTS
from mmar.utils import NpzError, atomic_write, read_npz

TARGET_FPS = 60.0
MIN_FPS, MAX_FPS = 30.0, 1000.0  # outside this a stride to 60 fps is meaningless
MIN_FRAMES = 2  # after the stride: one frame is dropped for velocities, one must remain

# SMPL+H G names its rate `mocap_framerate`, SMPL-X G `mocap_frame_rate`.
_FPS_KEYS = ("mocap_framerate", "mocap_frame_rate")
_POSE_WIDTHS = {156: "SMPL+H", 165: "SMPL-X"}  # both start with root (0:3) and body (3:66)
STORE_DTYPE = np.float32  # what mmar.data.store keeps every feature as
MAX_POSITION_M = 1000.0  # any translation or position (see the module docstring)
MAX_ANGLE_RAD = 1000.0  # any axis-angle magnitude; angles may be unwrapped (module docstring)


class SequenceError(ValueError):
    """A motion file that cannot be used; ``str(err)`` is ``"<file>: <problem>"``."""

    def __init__(self, path: str | Path, problem: str):
        self.path, self.problem = str(path), problem
        super().__init__(f"{path}: {problem}")


@dataclass(frozen=True)
class Bound:
    """A physical bound on the magnitude of value vectors, for :func:`check_values`' messages."""

    limit: float
    unit: str
    name: str


POSITION = Bound(MAX_POSITION_M, "m", "MAX_POSITION_M")
ANGLE = Bound(MAX_ANGLE_RAD, "rad", "MAX_ANGLE_RAD")


def check_real(
    path: str | Path, name: str, values: np.ndarray, error: type[SequenceError] = SequenceError
) -> None:
    """``values`` hold real numbers (integers or floats: not strings, booleans, complex)."""
    dtype = np.asarray(values).dtype
    if not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)):
        raise error(path, f"{name} has dtype {dtype}, expected numbers")


def check_values(
    path: str | Path,
    name: str,
    values: np.ndarray,
    bound: Bound | None = None,
    error: type[SequenceError] = SequenceError,
    rows: np.ndarray | None = None,
    row: str = "frame",
) -> None:
    """Raise ``error(path, ...)`` unless ``values`` (``[N, ..., 3]`` vectors for ``bound``, any
    ``[N, ...]`` without) are finite as :data:`STORE_DTYPE` and every vector's norm is within
    ``bound``. The message names the first bad ``row`` (``rows[i]`` where given: e.g. the sample
    indices of the valid samples checked)."""
    values = np.asarray(values)
    check_real(path, name, values, error)
    if values.size == 0:
        return
    flat = values.reshape(len(values), -1)
    with np.errstate(over="ignore", invalid="ignore"):
        stored = flat.astype(STORE_DTYPE)
    where = (lambda i: int(i)) if rows is None else (lambda i: int(rows[i]))
    bad = ~np.isfinite(stored).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        value = flat[i][~np.isfinite(stored[i])][0]
        if not np.isfinite(value):
            raise error(path, f"{name} has NaN/Inf (first at {row} {where(i)})")
        raise error(
            path,
            f"{name} has {value:.3g} (first at {row} {where(i)}), which "
            f"{np.dtype(STORE_DTYPE).name} (the store's dtype) holds as Inf",
        )
    if bound is not None:
        norms = np.linalg.norm(values.reshape(len(values), -1, 3).astype(np.float64), axis=-1)
        far = (norms > bound.limit).any(axis=1)
        if far.any():
            i = int(np.argmax(far))
            raise error(
                path,
                f"{name} has magnitude {norms[i].max():.3g} {bound.unit}, beyond {bound.name} = "
                f"{bound.limit:g} {bound.unit} (first at {row} {where(i)})",
            )


@dataclass(frozen=True)
class AmassSequence:
    """One motion: body axis-angle ``poses`` ``[N, 22, 3]`` and ``trans`` ``[N, 3]`` (float64).

    ``source_fps`` is the file's rate; ``stride`` is the frame stride already applied (1 as read).
    """

    path: str
    poses: np.ndarray
    trans: np.ndarray
    gender: str
    source_fps: float
    betas: np.ndarray
    stride: int = 1

    def at_60fps(self) -> AmassSequence:
        """Every ``frame_stride(source_fps)``-th frame; the result is treated as 60 fps (MotionMAR, SAGE)."""
        s = frame_stride(self.source_fps)
        return replace(self, poses=self.poses[::s], trans=self.trans[::s], stride=s)


def frame_stride(fps: float) -> int:
    """MotionMAR / SAGE: keep every ``round(fps / 60)``-th frame and treat the result as 60 fps."""
    return max(1, round(fps / TARGET_FPS))


def _decode_gender(path: Path, value: np.ndarray) -> str:
    if value.size != 1 or value.dtype.kind not in "US":
        raise SequenceError(
            path,
            f"gender must be one string ('male', 'female' or 'neutral'), got {value.size} "
            f"value(s) of dtype {value.dtype}",
        )
    item = value.reshape(-1)[0].item()
    if isinstance(item, bytes):
        item = item.decode("utf-8", errors="replace")
    return str(item).strip().lower()


def _open(path: Path, data: bytes | None) -> dict[str, np.ndarray]:
    if data is None and not path.is_file():
        raise SequenceError(path, "no such file")
    try:
        return read_npz(path if data is None else data)
    except NpzError as err:
        raise SequenceError(path, str(err)) from err


def load_sequence(path: str | Path, data: bytes | None = None) -> AmassSequence:
    """Read and validate one AMASS motion file. ``data`` may carry the file's bytes already read."""
    path = Path(path)
    arrays = _open(path, data)
    fps_key = next((k for k in _FPS_KEYS if k in arrays), None)
    if fps_key is None:
        if "poses" not in arrays and "betas" in arrays:
            raise SequenceError(path, "is a body-shape file (shape.npz), not a motion")
        raise SequenceError(path, f"missing frame rate ({' or '.join(_FPS_KEYS)})")
    for key in ("poses", "trans"):
        if key not in arrays:
            raise SequenceError(path, f"missing key {key!r} (found {sorted(arrays)})")

    try:
        fps = float(np.asarray(arrays[fps_key]).reshape(-1)[0])
    except (TypeError, ValueError, IndexError) as err:
        raise SequenceError(path, f"{fps_key} is not a number") from err
    if not math.isfinite(fps) or not MIN_FPS <= fps <= MAX_FPS:
        raise SequenceError(path, f"frame rate {fps} Hz outside [{MIN_FPS:g}, {MAX_FPS:g}] Hz")

    poses, trans = arrays["poses"], arrays["trans"]
    if poses.ndim != 2 or poses.shape[1] not in _POSE_WIDTHS:
        raise SequenceError(path, f"poses must be (N, 156) or (N, 165), got {poses.shape}")
    if trans.shape != (poses.shape[0], 3):
        raise SequenceError(
            path, f"trans must be ({poses.shape[0]}, 3) to match poses, got {trans.shape}"
        )
    for name, arr in (("poses", poses), ("trans", trans)):
        if not np.issubdtype(arr.dtype, np.floating):
            raise SequenceError(path, f"{name} has dtype {arr.dtype}, expected floats")
    check_values(path, "poses", poses.reshape(len(poses), -1, 3), ANGLE)
    check_values(path, "trans", trans, POSITION)
    if poses.shape[0] // frame_stride(fps) < MIN_FRAMES:
        raise SequenceError(path, f"too few frames ({poses.shape[0]} at {fps:g} Hz)")

    gender = _decode_gender(path, arrays["gender"]) if "gender" in arrays else "neutral"
    betas = arrays.get("betas", np.zeros(16)).reshape(-1)
    check_values(path, "betas", betas[:, None], row="beta")  # real and finite; unitless
    betas = betas.astype(np.float64)
    body = poses[:, : 3 * NUM_JOINTS].astype(np.float64).reshape(-1, NUM_JOINTS, 3)
    return AmassSequence(str(path), body, trans.astype(np.float64), gender, fps, betas)


def save_sequence(
    path: str | Path,
    poses: np.ndarray,
    trans: np.ndarray,
    fps: float,
    gender: str = "male",
    betas: np.ndarray | None = None,
    metadata: Mapping[str, str] | None = None,
) -> None:
    """Write an AMASS SMPL+H G-format npz (poses (N, 156) with zero hands), atomically.

    ``poses`` may be ``[N, 22, 3]`` / ``[N, 66]`` (body only) or ``[N, 156]``. ``metadata``: extra
    string fields (e.g. which model made a reconstruction); readers of AMASS ignore them.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(len(trans), -1)
    full = np.zeros((len(poses), 156))
    full[:, : poses.shape[1]] = poses
    with atomic_write(path) as tmp, open(tmp, "wb") as handle:
        np.savez(
            handle,
            poses=full,
            trans=np.asarray(trans, dtype=np.float64),
            mocap_framerate=np.float64(fps),
            gender=np.array(gender),
            betas=np.zeros(16) if betas is None else np.asarray(betas, dtype=np.float64),
            **{key: np.array(str(value)) for key, value in (metadata or {}).items()},
        )
