"""BVH motion capture -> AMASS-format npz on the 22-joint SMPL skeleton (``mmar import-bvh``).

1. :func:`read_bvh` parses HIERARCHY and MOTION (any channel order, any subset of position and
   rotation channels, CRLF or LF). Every defect raises :class:`BvhError` naming file and line.
2. :func:`bvh_forward_kinematics`: world rotations and positions of every BVH joint. A joint's
   local rotation composes its rotation channels in the listed order on column vectors
   ("Zrotation Yrotation Xrotation" -> Rz @ Ry @ Rx, degrees); a position channel replaces that
   component of the joint's OFFSET.
3. :func:`retarget` moves the motion onto SMPL bone by bone; :func:`import_bvh` writes the npz.

Retargeting. A calibration pose (frame 0, the T-pose added to the CMU clips, or the hierarchy's
zero pose) stands for SMPL's rest pose. The two postures differ: CMU's T-pose arms hang ~8 deg
below SMPL's and its legs, feet and neck sit at other set angles. Copying rotation changes alone
would carry those differences into every frame, so each SMPL joint gets a fixed rest alignment
``C_j`` taking its rest bones onto the calibration pose's corresponding bones (the minimal
rotation for one bone, the best fit for several). With ``G`` global rotations,

    G_smpl_j(t) = G_bvh(t) @ G_bvh(calibration)^T @ C_j

so each SMPL bone points where its source bone points, in every frame (exactly when the source
bone hangs rigidly from the mapped joint), and twists with the source joint. SMPL joints mapped to
``-`` keep their rest rotation relative to their parent. The BVH's Y-up world becomes AMASS's Z-up
one (+90 deg about X, on root orientation and translation), units become metres, and ``trans``
puts the SMPL pelvis on the source root (pelvis = ``J_0 + trans``). ``floor=True`` then shifts the
clip vertically so that its lowest foot joint (ankles and toes, whole clip) is at z = 0.

A joint map file has one ``<bvh_joint> <smpl_joint>`` pair per line (``#`` starts a comment; ``-``
as the BVH joint keeps that SMPL joint at rest); each of the 22 SMPL joints appears exactly once.
"""

from __future__ import annotations

import argparse
import itertools
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import roma
import torch

from mmar.body.rotations import axis_angle_to_rotmat, rotmat_to_axis_angle
from mmar.body.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, SMPL_MALE_REST_JOINTS, Skeleton
from mmar.data.amass import SequenceError, save_sequence

CMU_UNIT_M = 0.056444  # metres per unit of the CMU "MotionBuilder-friendly" BVH conversion
IMPORT_VERSION = 1  # bump when import_bvh writes other motion: cached imports are keyed on it
CMU_MAP: Mapping[str, str | None] = MappingProxyType(
    {
        "pelvis": "Hips", "left_hip": "LeftUpLeg", "right_hip": "RightUpLeg", "spine1": "Spine",
        "left_knee": "LeftLeg", "right_knee": "RightLeg", "spine2": "Spine1",
        "left_ankle": "LeftFoot", "right_ankle": "RightFoot", "spine3": None,
        "left_foot": "LeftToeBase", "right_foot": "RightToeBase", "neck": "Neck1",
        "left_collar": None, "right_collar": None, "head": "Head", "left_shoulder": "LeftArm",
        "right_shoulder": "RightArm", "left_elbow": "LeftForeArm", "right_elbow": "RightForeArm",
        "left_wrist": "LeftHand", "right_wrist": "RightHand",
    }
)  # fmt: skip
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # +90 deg about X
FEET = tuple(JOINT_INDEX[n] for n in ("left_ankle", "right_ankle", "left_foot", "right_foot"))
_REST = np.asarray(SMPL_MALE_REST_JOINTS)  # the protocol skeleton (DESIGN.md §4)
_CHANNELS = {(a + k).lower(): a + k for a in "XYZ" for k in ("position", "rotation")}


class BvhError(SequenceError):
    """A BVH or joint map file that cannot be used; ``str(err)``: ``"<file>: line <n>: <why>"``."""

    def __init__(self, path: str | Path, problem: str, line: int | None = None):
        super().__init__(path, problem if line is None else f"line {line}: {problem}")
        self.line = line


@dataclass(frozen=True)
class Bvh:
    """One parsed BVH file; ``motion`` ``[F, C]`` holds the channels joint after joint."""

    path: str
    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray  # [J, 3] in the file's units
    channels: tuple[tuple[str, ...], ...]  # per joint, canonical names such as "Zrotation"
    motion: np.ndarray
    frame_time: float

    @property
    def fps(self) -> float:
        fps = 1.0 / self.frame_time
        # Frame times are printed to ~7 digits: ".0083333" means 120 Hz, not 120.0005 Hz.
        return float(round(fps)) if abs(fps - round(fps)) < 1e-2 else fps


class _Hierarchy:
    """Recursive descent over the HIERARCHY tokens ``(token, line)``."""

    def __init__(self, path: Path, tokens: list[tuple[str, int]], end: int, motion: int | None):
        self.path, self.tokens, self.pos, self.end, self.motion = path, tokens, 0, end, motion
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[list[float]] = []
        self.channels: list[tuple[str, ...]] = []
        self.open: list[tuple[str, int]] = []  # unclosed '{' (owner, line), for the error

    def error(self, problem: str, line: int) -> BvhError:
        return BvhError(self.path, problem, line)

    def take(self, what: str) -> tuple[str, int]:
        if self.pos < len(self.tokens):
            self.pos += 1
            return self.tokens[self.pos - 1]
        if self.motion is None:
            raise self.error(f"file ends inside the hierarchy ({what} next): truncated", self.end)
        if self.open:
            owner, line = self.open[-1]
            problem = f"unbalanced braces: '{{' of {owner} (line {line}) not closed before MOTION"
            raise self.error(problem, self.motion)
        raise self.error(f"expected {what} before MOTION", self.motion)

    def expect(self, word: str) -> int:
        token, line = self.take(repr(word))
        if token != word:
            raise self.error(f"expected {word!r}, found {token!r}", line)
        return line

    def number(self, what: str, kind: type = float) -> float:
        token, line = self.take(what)
        value = _number(token, kind)
        if value is None:
            raise self.error(f"{what}: {token!r} is not a number", line)
        return value

    def channel(self, joint: str) -> str:
        token, line = self.take(f"a channel of {joint!r}")
        if token.lower() not in _CHANNELS:
            known = ", ".join(_CHANNELS.values())
            raise self.error(f"unknown channel {token!r} of {joint!r} (known: {known})", line)
        return _CHANNELS[token.lower()]

    def offset(self, owner: str) -> list[float]:
        return [self.number(f"OFFSET of {owner}") for _ in range(3)]

    def block(self, owner: str) -> None:
        self.open.append((owner, self.expect("{")))

    def root(self) -> None:
        self.expect("HIERARCHY")
        self.expect("ROOT")
        self.joint(-1)
        if self.pos < len(self.tokens):
            token, line = self.tokens[self.pos]
            problem = "unbalanced braces: '}' without '{'" if token == "}" else repr(token)
            raise self.error(f"{problem} after the ROOT joint closed", line)

    def joint(self, parent: int) -> None:
        name, name_line = self.take("a joint name")
        index = len(self.names)
        self.names.append(name)
        self.parents.append(parent)
        self.offsets.append([])
        self.channels.append(())
        self.block(f"joint {name!r}")
        while (token := self.take("'}'"))[0] != "}":
            word, line = token
            if word == "OFFSET":
                self.offsets[index] = self.offset(repr(name))
            elif word == "CHANNELS":
                count = self.number(f"channel count of {name!r}", int)
                self.channels[index] = tuple(self.channel(name) for _ in range(count))
            elif word == "JOINT":
                self.joint(index)
            elif word == "End":
                self.expect("Site")
                self.block(f"End Site of {name!r}")
                self.expect("OFFSET")
                self.offset(f"End Site of {name!r}")
                self.expect("}")
                self.open.pop()
            else:
                raise self.error(f"unexpected {word!r} in joint {name!r}", line)
        self.open.pop()
        if not self.offsets[index]:
            raise self.error(f"joint {name!r} has no OFFSET", name_line)


def _number(text: str, kind: type = float) -> Any:
    """``kind(text)``, or None where ``text`` is no such number."""
    try:
        return kind(text)
    except ValueError:
        return None


def _header(path: Path, lines: list[str], start: int, label: str, kind: type) -> tuple[int, Any]:
    """``(line index, value)`` of ``label`` ("Frames:") on the next non-blank line."""
    index = next((i for i in range(start, len(lines)) if lines[i].strip()), len(lines))
    if index == len(lines):
        raise BvhError(path, f"file ends before '{label} ...': truncated", len(lines))
    match = re.fullmatch(rf"{label}\s*(\S+)", lines[index].strip())
    value = _number(match.group(1), kind) if match else None
    if value is None:
        found = lines[index].strip()
        raise BvhError(path, f"expected '{label} <number>', found {found!r}", index + 1)
    return index, value


def _motion(path: Path, lines: list[str], start: int, frames: int, channels: int) -> np.ndarray:
    rows = [(i + 1, line.split()) for i, line in enumerate(lines[start:], start) if line.strip()]
    if len(rows) != frames:
        problem = f"{len(rows)} motion lines, but 'Frames: {frames}'"
        if len(rows) < frames:
            raise BvhError(path, f"{problem}: truncated", len(lines))
        raise BvhError(path, problem, rows[frames][0])
    for line, values in rows:
        if len(values) != channels:
            problem = f"{len(values)} values, the hierarchy declares {channels} channels"
            raise BvhError(path, problem, line)
    try:
        flat = itertools.chain.from_iterable(values for _, values in rows)
        motion = np.fromiter(map(float, flat), np.float64, frames * channels)
    except ValueError:
        line, value = next((n, v) for n, vs in rows for v in vs if _number(v) is None)
        raise BvhError(path, f"non-numeric motion value {value!r}", line) from None
    motion = motion.reshape(frames, channels)
    if not np.isfinite(motion).all():
        line = rows[np.argwhere(~np.isfinite(motion))[0, 0]][0]
        raise BvhError(path, "NaN or Inf in the motion", line)
    return motion


def read_bvh(path: str | Path) -> Bvh:
    """Parse one BVH file; any defect raises :class:`BvhError` with the file and line."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as err:
        raise BvhError(path, f"cannot read ({err.strerror or err})") from err
    motion_at = next((i for i, line in enumerate(lines) if line.strip() == "MOTION"), None)
    tokens = [(t, i + 1) for i, line in enumerate(lines[:motion_at]) for t in line.split()]
    tree = _Hierarchy(path, tokens, len(lines), None if motion_at is None else motion_at + 1)
    tree.root()
    if motion_at is None:
        raise BvhError(path, "no MOTION section after the hierarchy: truncated", len(lines))
    frames_at, frames = _header(path, lines, motion_at + 1, "Frames:", int)
    time_at, frame_time = _header(path, lines, frames_at + 1, "Frame Time:", float)
    if frames <= 0:
        raise BvhError(path, f"'Frames: {frames}': there is no motion", frames_at + 1)
    if not 0 < frame_time < float("inf"):
        raise BvhError(path, f"'Frame Time: {frame_time}' must be positive", time_at + 1)
    if not any(tree.channels):
        raise BvhError(path, "the hierarchy declares no channels", motion_at + 1)
    motion = _motion(path, lines, time_at + 1, frames, sum(map(len, tree.channels)))
    offsets = np.asarray(tree.offsets, dtype=np.float64)
    names, parents, channels = tuple(tree.names), tuple(tree.parents), tuple(tree.channels)
    return Bvh(str(path), names, parents, offsets, channels, motion, frame_time)


def euler_to_rotmat(axes: str, degrees: np.ndarray) -> np.ndarray:
    """``R = R_axes[0] @ R_axes[1] @ ...`` (intrinsic, column vectors); ``degrees`` ``[F, D]``.

    numpy rather than ``roma.euler_to_rotmat`` (equal, see the tests): ~50x faster on the
    90 000 joint rotations of a 3000-frame clip.
    """
    rotation = np.broadcast_to(np.eye(3), (len(degrees), 3, 3))
    for k, axis in enumerate(axes):
        i = "XYZ".index(axis)
        j, m = (i + 1) % 3, (i + 2) % 3
        cos, sin = np.cos(np.radians(degrees[:, k])), np.sin(np.radians(degrees[:, k]))
        factor = np.zeros((len(degrees), 3, 3))
        factor[:, i, i] = 1.0
        factor[:, j, j], factor[:, j, m], factor[:, m, j], factor[:, m, m] = cos, -sin, sin, cos
        rotation = rotation @ factor
    return rotation


def bvh_forward_kinematics(bvh: Bvh, motion: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """World rotations ``[F, J, 3, 3]`` and positions ``[F, J, 3]`` (file units) of every joint.

    ``motion`` ``[F, C]`` defaults to the file's; zeros give the hierarchy's rest pose.
    """
    values = bvh.motion if motion is None else motion
    columns = np.cumsum([0, *map(len, bvh.channels)])
    rotations: list[np.ndarray] = []
    positions: list[np.ndarray] = []
    for joint, (parent, channels) in enumerate(zip(bvh.parents, bvh.channels, strict=True)):
        own = values[:, columns[joint] : columns[joint + 1]]
        offset = np.repeat(bvh.offsets[joint][None], len(values), axis=0)
        for k, name in enumerate(channels):
            if name.endswith("position"):
                offset[:, "XYZ".index(name[0])] = own[:, k]
        angles = [k for k, name in enumerate(channels) if name.endswith("rotation")]
        local = euler_to_rotmat("".join(channels[k][0] for k in angles), own[:, angles])
        if parent < 0:
            rotations.append(local)
            positions.append(offset)
        else:
            rotations.append(rotations[parent] @ local)
            positions.append(positions[parent] + (rotations[parent] @ offset[..., None])[..., 0])
    return np.stack(rotations, axis=1), np.stack(positions, axis=1)


def _check_map(joint_map: Mapping[str, str | None], where: str | Path) -> None:
    unknown = sorted(set(joint_map) - set(JOINT_NAMES))
    missing = [name for name in JOINT_NAMES if name not in joint_map]
    if unknown or missing:
        problem = f"joint map: unknown SMPL joints {unknown}, SMPL joints not mapped {missing}"
        raise BvhError(where, f"{problem} (each of {list(JOINT_NAMES)} needs a BVH joint or '-')")
    if joint_map["pelvis"] is None:
        raise BvhError(where, "joint map: the pelvis needs a BVH joint (it carries the motion)")


def read_joint_map(path: str | Path) -> dict[str, str | None]:
    """Read a joint map file: ``<bvh_joint> <smpl_joint>`` lines, ``-`` = keep the joint at rest."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise BvhError(path, f"cannot read the joint map ({err})") from err
    joint_map: dict[str, str | None] = {}
    for number, line in enumerate(lines, 1):
        words = line.split("#", 1)[0].split()
        if len(words) not in (0, 2):
            raise BvhError(path, f"expected '<bvh_joint> <smpl_joint>', found {line!r}", number)
        if words and words[1] in joint_map:
            raise BvhError(path, f"SMPL joint {words[1]!r} is mapped twice", number)
        if words:
            joint_map[words[1]] = None if words[0] == "-" else words[0]
    _check_map(joint_map, path)
    return joint_map


def _sources(bvh: Bvh, joint_map: Mapping[str, str | None]) -> list[int | None]:
    """The BVH joint behind each SMPL joint (``None``: kept at rest relative to its parent)."""
    _check_map(joint_map, bvh.path)
    index = {name: i for i, name in enumerate(bvh.names)}
    unmatched = [n for n in JOINT_NAMES if joint_map[n] is not None and joint_map[n] not in index]
    if unmatched:
        absent = sorted({joint_map[n] for n in unmatched})
        problem = f"the skeleton does not fit the joint map: BVH joints {absent} are missing"
        raise BvhError(bvh.path, f"{problem}, so SMPL joints {unmatched} cannot be mapped (--map)")
    return [None if joint_map[n] is None else index[joint_map[n]] for n in JOINT_NAMES]


def _followers(joint: int, sources: list[int | None]) -> list[int]:
    """SMPL joints placed by ``joint``'s rotation alone: the first mapped joint down each branch."""
    found = []
    for child in (c for c, p in enumerate(PARENTS) if p == joint):
        found += [child] if sources[child] is not None else _followers(child, sources)
    return found


def _rest_alignment(rest: np.ndarray, calibration: np.ndarray) -> np.ndarray:
    """``C`` with ``C @ rest_bone ~ calibration_bone`` for ``[K, 3]`` bone vectors (directions)."""
    u, v = (torch.from_numpy(b / np.linalg.norm(b, axis=-1)[:, None]) for b in (rest, calibration))
    if len(u) > 1:
        return roma.rigid_vectors_registration(u, v).numpy()
    if len(u) == 0:
        return np.eye(3)
    # The minimal rotation, so the source joint's twist about the bone carries over unchanged.
    axis = torch.linalg.cross(u[0], v[0])
    sin, cos = axis.norm(), torch.dot(u[0], v[0])
    return axis_angle_to_rotmat(axis / sin.clamp_min(1e-12) * torch.atan2(sin, cos)).numpy()


def _smpl_global(bvh_rot: np.ndarray, calibration: list, sources: list, path: str) -> np.ndarray:
    """SMPL global rotations ``[F, 22, 3, 3]`` from the BVH's ``[F, J, 3, 3]`` (see the top)."""
    calib_rot, calib_pos = calibration
    smpl: list[np.ndarray] = []
    for joint, source in enumerate(sources):
        if source is None:
            smpl.append(smpl[PARENTS[joint]])
            continue
        followers = [f for f in _followers(joint, sources) if sources[f] != source]
        bones = calib_pos[[sources[f] for f in followers]] - calib_pos[source]
        moving = np.linalg.norm(bones, axis=-1) > 1e-9
        align = _rest_alignment((_REST[followers] - _REST[joint])[moving], bones[moving])
        if joint == 0:
            # The pelvis keeps the source root's frame, both being the body frame of an upright
            # T-pose facing +Z: hips and spine sit by different anatomical conventions in the two
            # skeletons, and fitting them would pitch the pelvis (~15 deg for CMU). A large fit
            # means that the calibration pose does not face +Z.
            if np.trace(align) < 1 + 2 * np.cos(np.radians(45)):
                raise BvhError(path, "the calibration pose does not face +Z with +Y up")
            align = np.eye(3)
        smpl.append(bvh_rot[:, source] @ calib_rot[source].T @ align)
    return np.stack(smpl, axis=1)


def retarget(
    bvh: Bvh,
    joint_map: Mapping[str, str | None] = CMU_MAP,
    scale: float = CMU_UNIT_M,
    calibration: int | None = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """SMPL body poses ``[N, 22, 3]`` (axis-angle) and ``trans`` ``[N, 3]`` (m), AMASS's Z-up world.

    ``calibration`` is the frame standing for SMPL's rest pose, left out of the output (CMU: frame
    0, the added T-pose); ``None`` calibrates on the hierarchy's zero pose and keeps every frame.
    ``scale`` is metres per BVH unit.
    """
    sources = _sources(bvh, joint_map)
    rotations, positions = bvh_forward_kinematics(bvh)
    if calibration is None:
        calib = [x[0] for x in bvh_forward_kinematics(bvh, np.zeros_like(bvh.motion[:1]))]
    elif 0 <= calibration < len(bvh.motion) and len(bvh.motion) > 1:
        calib = [rotations[calibration], positions[calibration]]
        rotations, positions = (np.delete(x, calibration, axis=0) for x in (rotations, positions))
    else:
        problem = f"calibration frame {calibration} leaves no motion ({len(bvh.motion)} frames)"
        raise BvhError(bvh.path, problem)
    world = Y_UP_TO_Z_UP @ _smpl_global(rotations, calib, sources, bvh.path)
    parents = world[:, list(PARENTS[1:])]
    local = np.concatenate([world[:, :1], parents.swapaxes(-1, -2) @ world[:, 1:]], axis=1)
    trans = scale * positions[:, sources[0]] @ Y_UP_TO_Z_UP.T - _REST[0]
    return rotmat_to_axis_angle(torch.from_numpy(local)).numpy(), trans


def floor_aligned(poses: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """``trans`` shifted vertically so that the lowest foot joint of the clip is at z = 0."""
    local = axis_angle_to_rotmat(torch.from_numpy(poses))
    _, joints = Skeleton.smplh_male().forward_kinematics(local, torch.from_numpy(trans))
    return trans - np.array([0.0, 0.0, float(joints[:, FEET, 2].min())])


def import_bvh(
    path: str | Path,
    out: str | Path,
    fps: float | None = None,
    joint_map: Mapping[str, str | None] = CMU_MAP,
    scale: float = CMU_UNIT_M,
    calibration: int | None = 0,
    floor: bool = False,
) -> tuple[int, float]:
    """Import one BVH file as an AMASS-format npz at ``out`` (atomic); ``(frames, fps)`` written.

    ``fps`` (default: the file's rate) must divide the file's rate; 120 -> 60 Hz keeps every
    second motion frame, starting with the first.
    """
    bvh = read_bvh(path)
    stride = 1 if fps is None else max(1, round(bvh.fps / fps))
    if fps is not None and abs(bvh.fps / stride - fps) > 1e-3 * fps:
        raise BvhError(path, f"cannot resample {bvh.fps:g} Hz to {fps:g} Hz by dropping frames")
    poses, trans = retarget(bvh, joint_map, scale, calibration)
    poses, trans = poses[::stride], trans[::stride]
    if floor:
        trans = floor_aligned(poses, trans)
    save_sequence(out, poses, trans, bvh.fps / stride, gender="male")
    return len(poses), bvh.fps / stride


def _jobs(inputs: list[Path], out: Path) -> list[tuple[Path, Path]]:
    """``(BVH file, output file)`` pairs; folders are searched recursively, layout kept."""
    found = []
    for item in inputs:
        if item.is_dir():
            files = sorted(p for p in item.rglob("*") if p.suffix.lower() == ".bvh" and p.is_file())
            found += [(p, p.relative_to(item)) for p in files]
        else:
            found.append((item, Path(item.name)))
    return [(p, out / rel.with_name(f"{rel.stem}_poses.npz")) for p, rel in found]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mmar import-bvh",
        description="Import BVH mocap (default: CMU's MotionBuilder-friendly skeleton) as "
        "AMASS-format <name>_poses.npz on the 22-joint SMPL skeleton.",
    )
    add = parser.add_argument
    add("inputs", nargs="+", type=Path, help="BVH files or folders (searched recursively)")
    add("--out", type=Path, required=True, help="output folder")
    add("--fps", type=float, choices=(60.0, 120.0), help="output rate (default: the file's)")
    add("--map", type=Path, help="joint map file, '<bvh_joint> <smpl_joint>' lines")
    add("--scale", type=float, default=CMU_UNIT_M, help="metres per BVH unit (default: CMU's)")
    add("--rest-pose", action="store_true", help="calibrate on the zero pose, keep frame 0")
    add("--floor", action="store_true", help="shift each clip so its lowest foot is at z = 0")
    return parser


def cli(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        joint_map = CMU_MAP if args.map is None else read_joint_map(args.map)
    except BvhError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    jobs = _jobs(args.inputs, args.out)
    if not jobs:
        print(f"error: no .bvh files in {', '.join(map(str, args.inputs))}", file=sys.stderr)
        return 2
    written: dict[Path, Path] = {}
    for path, out in jobs:
        try:
            if out in written:
                raise BvhError(path, f"same output {out} as {written[out]}: rename one of them")
            calibration = None if args.rest_pose else 0
            frames, fps = import_bvh(
                path, out, args.fps, joint_map, args.scale, calibration, args.floor
            )
        except (SequenceError, OSError) as err:
            print(f"FAILED {err}", file=sys.stderr)
            continue
        written[out] = path
        print(f"{path} -> {out} ({frames} frames at {fps:g} Hz)")
    failed = len(jobs) - len(written)
    print(f"imported {len(written)} of {len(jobs)} BVH files into {args.out}, {failed} failed")
    return 1 if failed else 0
