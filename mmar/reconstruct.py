"""``mmar reconstruct``: a trained model on recordings, written as AMASS-format npz (and BVH, pictures).

An input is a tracker recording (``.npz`` or ``.csv``, docs/conventions.md "Tracker recordings"; a
device file without a body is one), or a body to take the trackers from: an AMASS-format ``.npz``
or a ``.bvh`` clip (imported as ``mmar import-bvh`` does). A body is also the ground truth: it is
written beside the reconstruction at the same 60 fps frames (``<name>.gt.npz``) and drawn with it.
A file that cannot be read or reconstructed is reported and skipped; the exit code is 1 then.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmar.data.amass import SequenceError
from mmar.models.precision import CHOICES as PRECISIONS

INPUTS = (".npz", ".csv", ".bvh")
PICTURES = ("png", "gif", "mp4")


@dataclass
class Loaded:
    """What one input file gives: the tracker recording and, when it has one, the body."""

    recording: object
    body: tuple[np.ndarray, np.ndarray, float] | None  # poses [N, 22, 3], trans [N, 3], fps


def read_input(path: Path, model) -> Loaded:
    """The trackers ``model`` reads (and the ground-truth body, if any) of one input file."""
    from mmar.data.amass import load_sequence
    from mmar.data.recording import load_recording, recording_from_body, tracker_names
    from mmar.utils import read_npz

    keys = set(read_npz(path)) if path.suffix == ".npz" else set()  # what the file holds, read once
    body = None
    if path.suffix == ".bvh":
        from mmar.data.bvh import read_bvh, retarget

        bvh = read_bvh(path)
        body = (*retarget(bvh), bvh.fps)
    elif {"poses", "trans"} <= keys:
        sequence = load_sequence(path)
        body = (sequence.poses, sequence.trans, sequence.source_fps)
    if path.suffix == ".csv" or any(key.endswith("_position") for key in keys):
        return Loaded(load_recording(path), body)  # a recording; a device file's body is its truth
    if body is None:
        raise SequenceError(path, "neither a tracker recording nor a body (poses, trans)")
    names = tracker_names(model.tracked_joints)
    return Loaded(recording_from_body(*body, model.skeleton, names), body)


def ground_truth(body, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The body at the reconstruction's frame times (nearest frame: AMASS rates are multiples)."""
    poses, trans, fps = body
    index = np.clip(np.rint(times * fps).astype(int), 0, len(poses) - 1)
    return poses[index], trans[index]


def _jobs(inputs: list[Path], out: Path) -> list[tuple[Path, Path]]:
    """``(input, output stem)``; folders are searched recursively and their layout kept."""
    jobs = []
    for given in inputs:
        if given.is_dir():
            found = sorted(p for p in given.rglob("*") if p.suffix in INPUTS and p.is_file())
            jobs += [(p, out / p.relative_to(given).with_suffix("")) for p in found]
        else:
            jobs.append((given, out / given.stem))
    return jobs


def reconstruct_file(model, path: Path, stem: Path, bvh: bool, picture: str | None) -> list[Path]:
    """Reconstruct one input; the files written."""
    loaded = read_input(path, model)
    poses = model.poses(loaded.recording)
    result = model.reconstruct(poses)
    written = [result.save(stem.with_suffix(".npz"), source=str(path))]
    gt_path = None
    if loaded.body is not None:
        from mmar.data.amass import save_sequence

        gt_path = stem.with_name(stem.name + ".gt.npz")
        save_sequence(gt_path, *ground_truth(loaded.body, poses.times - poses.times[0]), result.fps)
        written.append(gt_path)
    if bvh:
        from mmar.data.bvh import write_bvh

        bvh_path = stem.with_suffix(".bvh")
        written.append(write_bvh(bvh_path, result.poses, result.trans, result.fps, model.skeleton))
    if picture:
        from mmar.viz import compare, visualize

        out = stem.with_suffix(f".{picture}")
        if gt_path is None:
            written.append(visualize(written[0], out, skeleton=model.skeleton))
        else:
            written.append(compare(written[0], gt_path, out, skeleton=model.skeleton))
    return written


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mmar reconstruct",
        description="Reconstruct full bodies from tracker recordings (or from the trackers of "
        "bodies: AMASS npz, BVH) with a trained model; AMASS-format npz out.",
    )
    add = parser.add_argument
    add("inputs", nargs="+", type=Path, help="recordings, bodies or folders (searched recursively)")
    add("--model", required=True, help="a run record (.json), a stage folder, or official:s1|s2|s3")
    add("--out", type=Path, required=True, help="output folder")
    add(
        "--bvh",
        action="store_true",
        help="also write BVH on the SMPL skeleton (mmar import-bvh --smpl)",
    )
    add(
        "--picture",
        choices=PICTURES,
        help="also draw it (beside the ground truth when there is one)",
    )
    add("--device", default="cpu", help="torch device: cpu (default) or cuda")
    add("--precision", choices=("exact", *PRECISIONS), default="exact",
        help="MAN's inference path (docs/speed.md): exact (default), or the fast path in fp32 "
        "(equal to 1e-5), bf16, int8 or auto")  # fmt: skip
    add("--override", action="append", default=[], metavar="KEY=VALUE",
        help="Hydra override for a stage-folder model (e.g. data=amass_s2); repeatable")  # fmt: skip
    add("--no-progress", action="store_true")
    return parser


def cli(argv: list[str] | None = None) -> int:
    from rich.progress import Progress

    import mmar

    args = _parser().parse_args(argv)
    jobs = _jobs(args.inputs, args.out)
    if not jobs:
        print(f"error: no {'/'.join(INPUTS)} files in {', '.join(map(str, args.inputs))}",
              file=sys.stderr)  # fmt: skip
        return 2
    model = mmar.load(args.model, args.override, args.device)
    if args.precision != "exact":
        model.set_precision(args.precision)
    started, failed, stems = time.perf_counter(), 0, {}
    with Progress(disable=args.no_progress, transient=True) as bar:
        task = bar.add_task("reconstructing", total=len(jobs))
        for path, stem in jobs:
            try:
                if stem in stems:
                    raise ValueError(f"same output {stem}.npz as {stems[stem]}: rename one")
                stems[stem] = path
                written = reconstruct_file(model, path, stem, args.bvh, args.picture)
                bar.console.print(f"{path} -> {', '.join(p.name for p in written)}", soft_wrap=True)
            except (SequenceError, ValueError, OSError, RuntimeError) as error:
                failed += 1
                bar.console.print(f"FAILED {path}: {error}", soft_wrap=True)
            bar.advance(task)
    seconds = time.perf_counter() - started
    print(f"reconstructed {len(jobs) - failed} of {len(jobs)} files into {args.out} in "
          f"{seconds:.1f} s, {failed} failed")  # fmt: skip
    return 1 if failed else 0
