"""The BVH file format: :func:`read_bvh` parses HIERARCHY and MOTION into a :class:`Bvh`.

Any channel order, any subset of position and rotation channels, CRLF or LF. Every defect raises
:class:`BvhError` naming file and line. Every number must be finite as float32 (the store's dtype:
``1e300`` is not) and a rotation channel within :data:`MAX_ROTATION_DEG` (the degrees of
:data:`mmar.data.amass.MAX_ANGLE_RAD`); positions are in the file's units here, so their bound in
metres is :func:`mmar.data.bvh.retarget.retarget`'s.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mmar.data.amass import MAX_ANGLE_RAD, STORE_DTYPE, SequenceError

_CHANNELS = {(a + k).lower(): a + k for a in "XYZ" for k in ("position", "rotation")}
MAX_ROTATION_DEG = float(np.degrees(MAX_ANGLE_RAD))  # ~57 296 deg: Euler angles may be unwrapped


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
        if not _storable(value):
            raise self.error(
                f"{what}: {token!r} is not finite as float32 (the store's dtype)", line
            )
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


def _storable(values: Any) -> np.ndarray | bool:
    """Whether ``values`` are finite once converted to the store's dtype (elementwise)."""
    with np.errstate(over="ignore"):
        return np.isfinite(np.asarray(values, dtype=np.float64).astype(STORE_DTYPE))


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


def _motion(path: Path, lines: list[str], start: int, frames: int, names: list[str]) -> np.ndarray:
    """The ``[frames, channels]`` motion values, each finite as float32, rotations bounded."""
    channels = len(names)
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
    if not _storable(motion).all():
        row, column = np.argwhere(~_storable(motion))[0]
        problem = f"motion value {motion[row, column]:g} ({names[column]}) is Inf as float32"
        raise BvhError(path, f"{problem} (the store's dtype)", rows[row][0])
    rotation = np.array([name.endswith("rotation") for name in names])
    beyond = rotation & (np.abs(motion) > MAX_ROTATION_DEG)
    if beyond.any():
        row, column = np.argwhere(beyond)[0]
        problem = f"{names[column]} {motion[row, column]:g} deg beyond +-{MAX_ROTATION_DEG:.0f} deg"
        raise BvhError(path, f"{problem} (MAX_ANGLE_RAD = {MAX_ANGLE_RAD:g} rad)", rows[row][0])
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
    names = [f"{tree.names[j]} {c}" for j, joint in enumerate(tree.channels) for c in joint]
    motion = _motion(path, lines, time_at + 1, frames, names)
    offsets = np.asarray(tree.offsets, dtype=np.float64)
    names, parents, channels = tuple(tree.names), tuple(tree.parents), tuple(tree.channels)
    return Bvh(str(path), names, parents, offsets, channels, motion, frame_time)
