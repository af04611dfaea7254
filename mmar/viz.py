"""Draw AMASS-format motion as the 22-joint skeleton (``mmar visualize``): PNG, GIF or MP4.

Any npz that :func:`mmar.data.amass.load_sequence` accepts is posed by FK of the protocol skeleton
(or a user's SMPL-H model). Rendering is headless (Agg canvases, no pyplot). Left limbs are blue,
right limbs red, so a mirrored import shows at a glance; grey lines on the floor are the skeleton's
shadow (z = 0), to judge foot contact.

- ``.png``: a filmstrip of evenly spaced frames seen from the front-left of the mean heading, the
  same frames overlaid in the world coloured by time, and the root trajectory from above with the
  facing direction;
- ``.gif`` (Pillow, shipped with matplotlib) / ``.mp4`` (needs ffmpeg): the motion in real time,
  the camera following the pelvis.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from matplotlib import animation, colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.body.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, Skeleton
from mmar.data.amass import SequenceError, load_sequence
from mmar.data.body_model import skeleton_from_model_file
from mmar.utils import atomic_write

BONES = tuple((PARENTS[j], j) for j in range(1, len(PARENTS)))
_SIDE_COLOURS = {"left": "tab:blue", "right": "tab:red"}
BONE_COLOURS = tuple(_SIDE_COLOURS.get(JOINT_NAMES[j].split("_")[0], "0.2") for _, j in BONES)
ANIMATION_FPS = 20.0  # GIF/MP4 frame rate by default: smooth enough, and small files
HALF_WIDTH = 0.8  # metres shown around the pelvis in the close-up views
_LEFT, _RIGHT = JOINT_INDEX["left_hip"], JOINT_INDEX["right_hip"]


def joint_positions(
    npz_path: str | Path, skeleton: Skeleton | None = None
) -> tuple[np.ndarray, float]:
    """World joint positions ``[N, 22, 3]`` (m, Z-up) of an AMASS-format file, and its frame rate."""
    sequence = load_sequence(npz_path)
    skeleton = skeleton or Skeleton.smplh_male()
    local = axis_angle_to_rotmat(torch.from_numpy(sequence.poses))
    _, positions = skeleton.forward_kinematics(local, torch.from_numpy(sequence.trans))
    return positions.numpy(), sequence.source_fps


def facing(positions: np.ndarray) -> np.ndarray:
    """Horizontal unit facing direction ``[..., 2]``: the hip line (right to left) crossed with up."""
    left = positions[..., _LEFT, :] - positions[..., _RIGHT, :]
    forward = np.stack([left[..., 1], -left[..., 0]], axis=-1)  # left x (0, 0, 1): SMPL's +Z
    return forward / np.linalg.norm(forward, axis=-1, keepdims=True).clip(1e-9)


def _draw(ax, joints: np.ndarray, colours=BONE_COLOURS, shadow: bool = True) -> tuple[list, list]:
    """Draw one skeleton ``[22, 3]``; returns its (bone, shadow) line artists."""
    bones = [
        ax.plot(*joints[[p, j]].T, color=c, lw=2)[0]
        for (p, j), c in zip(BONES, colours, strict=True)
    ]
    flat = joints * [1.0, 1.0, 0.0]
    shadows = [ax.plot(*flat[[p, j]].T, color="0.75", lw=1)[0] for p, j in BONES] if shadow else []
    return bones, shadows


def _box(ax, low: np.ndarray, high: np.ndarray) -> None:
    """Show ``[low, high]`` at one scale on all three axes (metres look like metres)."""
    ax.set(xlim=(low[0], high[0]), ylim=(low[1], high[1]), zlim=(low[2], high[2]))
    ax.set_box_aspect(tuple(high - low), zoom=1.3)


def _follow(ax, joints: np.ndarray, top: float) -> None:
    """A close-up box around the pelvis of one skeleton ``[22, 3]``, from the floor to ``top``."""
    half = np.array([HALF_WIDTH, HALF_WIDTH, 0.0])
    _box(ax, joints[0] * [1, 1, 0] - half, joints[0] * [1, 1, 0] + half + [0, 0, top])


def _close_up(ax, azim: float) -> None:
    ax.view_init(elev=12, azim=azim)
    ax.set(xticklabels=[], yticklabels=[], zticklabels=[])


def _view_azimuth(positions: np.ndarray) -> float:
    """Camera azimuth (deg) at the front-left of the clip's mean heading."""
    heading = facing(positions).mean(axis=0)
    return float(np.degrees(np.arctan2(heading[1], heading[0]))) + 45


def _pick(count: int, frames: int) -> np.ndarray:
    return np.unique(np.linspace(0, count - 1, max(1, min(frames, count))).round().astype(int))


def _world(ax, positions: np.ndarray, picked: np.ndarray, azim: float) -> None:
    """The picked frames overlaid where they happen, coloured by time, and the pelvis's path."""
    colours = colormaps["viridis"](np.linspace(0, 1, len(picked)))
    for frame, colour in zip(picked, colours, strict=True):
        _draw(ax, positions[frame], colours=[colour] * len(BONES), shadow=False)
    ax.plot(*(positions[:, 0] * [1, 1, 0]).T, color="0.6", lw=1)
    points = positions.reshape(-1, 3)
    _box(ax, points.min(0) * [1, 1, 0] - [0.3, 0.3, 0], points.max(0) + 0.3)
    ax.view_init(elev=20, azim=azim)
    ax.set_title("the frames above in the world (dark = early)", fontsize=10)


def _from_above(ax, positions: np.ndarray, picked: np.ndarray, fps: float):
    """Pelvis (coloured by time) and head paths on the floor, facing arrows at the picked frames."""
    root, head = positions[:, 0, :2], positions[:, JOINT_INDEX["head"], :2]
    speed = np.linalg.norm(np.diff(root, axis=0), axis=1).sum() * fps / max(len(root) - 1, 1)
    ax.plot(*head.T, color="0.7", lw=1, label="head")
    points = ax.scatter(*root.T, c=np.arange(len(root)) / fps, s=4, cmap="viridis")
    arrows = facing(positions[picked]) * 0.3
    ax.quiver(*root[picked].T, *arrows.T, angles="xy", scale_units="xy", scale=1, width=0.006)
    ax.plot(*root[0], "ko", label="start")
    # A square view of at least 1 m, so that a straight or standing clip is not a sliver.
    extent = np.concatenate([root, head, root[picked] + arrows])
    centre = (extent.min(0) + extent.max(0)) / 2
    half = max(float((extent.max(0) - extent.min(0)).max()) / 2 + 0.1, 0.5)
    ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half))
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)")
    ax.set_title(f"pelvis from above, arrows = facing ({speed:.2f} m/s)", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    return points


def _filmstrip(positions: np.ndarray, fps: float, out: Path, frames: int, title: str) -> None:
    picked = _pick(len(positions), frames)
    azim, top = _view_azimuth(positions), float(positions[..., 2].max()) + 0.1
    fig = Figure(figsize=(max(2.2 * len(picked), 12), 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    strip, overview = fig.subfigures(2, 1, height_ratios=(2.8, 4.7))
    for k, frame in enumerate(picked):
        ax = strip.add_subplot(1, len(picked), k + 1, projection="3d")
        _draw(ax, positions[frame])
        _follow(ax, positions[frame], top)
        _close_up(ax, azim)
        ax.set_title(f"t = {frame / fps:.2f} s", fontsize=10)
    strip.suptitle(title)
    grid = overview.add_gridspec(1, 2, width_ratios=(1.5, 1))
    _world(overview.add_subplot(grid[0], projection="3d"), positions, picked, azim)
    top_view = overview.add_subplot(grid[1])
    overview.colorbar(_from_above(top_view, positions, picked, fps), ax=top_view, label="time (s)")
    with atomic_write(out) as tmp:
        fig.savefig(tmp, dpi=90, format="png")


def comparison_strip(
    truth: np.ndarray, prediction: np.ndarray, fps: float, out: Path, title: str, frames: int = 6
) -> Path:
    """Ground truth (top row) above the prediction (bottom row, the truth in grey behind it) at
    evenly spaced frames of one sequence, ``[N, 22, 3]`` each, seen from one camera; a PNG."""
    picked = _pick(len(truth), frames)
    azim = _view_azimuth(truth)
    top = float(max(truth[..., 2].max(), prediction[..., 2].max())) + 0.1
    fig = Figure(figsize=(2.2 * len(picked), 5.0), layout="constrained")
    FigureCanvasAgg(fig)
    grey = ["0.7"] * len(BONES)
    for row, label in enumerate(("ground truth", "prediction")):
        for k, frame in enumerate(picked):
            ax = fig.add_subplot(2, len(picked), row * len(picked) + k + 1, projection="3d")
            if row:
                _draw(ax, truth[frame], colours=grey, shadow=False)
            _draw(ax, (prediction if row else truth)[frame])
            _follow(ax, truth[frame], top)
            _close_up(ax, azim)
            ax.set_title(f"{label}, t = {frame / fps:.2f} s", fontsize=9)
    fig.suptitle(title)
    with atomic_write(out) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    return out


def _animation(
    positions: np.ndarray, fps: float, out: Path, frames: int | None, title: str
) -> None:
    writer_name = "pillow" if out.suffix.lower() == ".gif" else "ffmpeg"
    if not animation.writers.is_available(writer_name):
        need = "Pillow" if writer_name == "pillow" else "ffmpeg on PATH"
        raise RuntimeError(f"{out}: writing {out.suffix} needs {need}, which is not available")
    count = len(positions) if frames is None else frames
    picked = _pick(len(positions), min(count, round(len(positions) * ANIMATION_FPS / fps)))
    rate = len(picked) * fps / len(positions)  # keeps real-time playback
    fig = Figure(figsize=(4, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    _close_up(ax, _view_azimuth(positions))
    ax.plot(*(positions[:, 0] * [1, 1, 0]).T, color="0.85", lw=1)
    bones, shadows = _draw(ax, positions[picked[0]])
    top = float(positions[..., 2].max()) + 0.1

    def update(k: int) -> None:
        joints = positions[picked[k]]
        for (p, j), bone, shadow in zip(BONES, bones, shadows, strict=True):
            bone.set_data_3d(*joints[[p, j]].T)
            shadow.set_data_3d(*(joints[[p, j]] * [1.0, 1.0, 0.0]).T)
        _follow(ax, joints, top)
        ax.set_title(f"{title}\nt = {picked[k] / fps:.2f} s", fontsize=9)

    movie = animation.FuncAnimation(fig, update, frames=len(picked))
    with atomic_write(out) as tmp:
        movie.save(tmp, writer=animation.writers[writer_name](fps=rate), dpi=80)


def visualize(
    npz_path: str | Path,
    out_path: str | Path,
    frames: int | None = None,
    skeleton: Skeleton | None = None,
) -> Path:
    """Draw the motion in ``npz_path`` into ``out_path`` (.png, .gif or .mp4); returns the path.

    ``frames``: how many evenly spaced frames to draw (PNG default 8; GIF/MP4 default: the clip at
    ~20 fps, played in real time).
    """
    out = Path(out_path)
    kinds = {".png": "filmstrip", ".gif": "animation", ".mp4": "animation"}
    if out.suffix.lower() not in kinds:
        raise ValueError(f"{out}: unknown output type {out.suffix!r} (use .png, .gif or .mp4)")
    if frames is not None and frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    positions, fps = joint_positions(npz_path, skeleton)
    title = f"{Path(npz_path).name}: {len(positions)} frames at {fps:g} Hz"
    if kinds[out.suffix.lower()] == "filmstrip":
        _filmstrip(positions, fps, out, 8 if frames is None else frames, title)
    else:
        _animation(positions, fps, out, frames, title)
    return out


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="mmar visualize", description="Draw an AMASS-format motion file as a skeleton."
    )
    parser.add_argument("npz", type=Path, help="AMASS-format motion file")
    parser.add_argument("--out", type=Path, required=True, help="output .png, .gif or .mp4")
    parser.add_argument("--frames", type=int, help="number of frames to draw")
    parser.add_argument("--model", type=Path, help="SMPL-H model.npz (default: built-in skeleton)")
    args = parser.parse_args(argv)
    try:
        skeleton = None if args.model is None else skeleton_from_model_file(args.model)
        print(visualize(args.npz, args.out, args.frames, skeleton))
    except (SequenceError, ValueError, RuntimeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0
