"""BVH motion capture <-> AMASS-format npz on the 22-joint SMPL skeleton (``mmar import-bvh``).

1. :mod:`mmar.data.bvh.reader`: :func:`read_bvh` parses a BVH file into a :class:`Bvh`; every
   defect raises :class:`BvhError` naming file and line.
2. :mod:`mmar.data.bvh.retarget`: :func:`bvh_forward_kinematics` poses the BVH skeleton and
   :func:`retarget` moves its motion onto SMPL bone by bone, as a joint map says
   (:func:`read_joint_map`; :data:`CMU_MAP` for CMU's skeleton).
3. Here: :func:`import_bvh` writes one clip as an npz; :func:`cli` is ``mmar import-bvh``.
4. :mod:`mmar.data.bvh.writer`: :func:`write_bvh` writes AMASS-format motion as a BVH on the SMPL
   skeleton, which ``mmar import-bvh --smpl`` (:data:`SMPL_MAP`) reads back as the same motion.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path

from mmar.data.amass import SequenceError, save_sequence
from mmar.data.bvh.reader import Bvh, BvhError, read_bvh
from mmar.data.bvh.retarget import (
    CMU_MAP,
    CMU_UNIT_M,
    FEET,
    Y_UP_TO_Z_UP,
    bvh_forward_kinematics,
    euler_to_rotmat,
    floor_aligned,
    read_joint_map,
    retarget,
)
from mmar.data.bvh.writer import SMPL_MAP, SMPL_UNIT_M, write_bvh

__all__ = [
    "CMU_MAP",
    "CMU_UNIT_M",
    "FEET",
    "IMPORT_VERSION",
    "SMPL_MAP",
    "SMPL_UNIT_M",
    "Y_UP_TO_Z_UP",
    "Bvh",
    "BvhError",
    "bvh_forward_kinematics",
    "cli",
    "euler_to_rotmat",
    "floor_aligned",
    "import_bvh",
    "read_bvh",
    "read_joint_map",
    "retarget",
    "write_bvh",
]
IMPORT_VERSION = 1  # bump when import_bvh writes other motion: cached imports are keyed on it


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
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--map", type=Path, help="joint map file, '<bvh_joint> <smpl_joint>' lines")
    source.add_argument(
        "--smpl",
        action="store_true",
        help="a BVH written by mmar (mmar reconstruct --bvh): SMPL joint names, centimetres, "
        "zero pose = rest pose",
    )
    add("--scale", type=float, help="metres per BVH unit (default: CMU's, or 0.01 with --smpl)")
    add("--rest-pose", action="store_true", help="calibrate on the zero pose, keep frame 0")
    add("--floor", action="store_true", help="shift each clip so its lowest foot is at z = 0")
    return parser


def cli(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        preset = SMPL_MAP if args.smpl else CMU_MAP
        joint_map = preset if args.map is None else read_joint_map(args.map)
    except BvhError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    jobs = _jobs(args.inputs, args.out)
    if not jobs:
        print(f"error: no .bvh files in {', '.join(map(str, args.inputs))}", file=sys.stderr)
        return 2
    scale = (SMPL_UNIT_M if args.smpl else CMU_UNIT_M) if args.scale is None else args.scale
    # An mmar BVH has no added T-pose: its zero pose is the rest pose and frame 0 is motion.
    calibration = None if args.rest_pose or args.smpl else 0
    written: dict[Path, Path] = {}
    for path, out in jobs:
        try:
            if out in written:
                raise BvhError(path, f"same output {out} as {written[out]}: rename one of them")
            frames, fps = import_bvh(path, out, args.fps, joint_map, scale, calibration, args.floor)
        except (SequenceError, OSError) as err:
            print(f"FAILED {err}", file=sys.stderr)
            continue
        written[out] = path
        print(f"{path} -> {out} ({frames} frames at {fps:g} Hz)")
    failed = len(jobs) - len(written)
    print(f"imported {len(written)} of {len(jobs)} BVH files into {args.out}, {failed} failed")
    return 1 if failed else 0
