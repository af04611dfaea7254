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

``mmar visualize --compare PRED GT`` (:func:`compare`) draws a prediction against its ground truth
on common frame times (:func:`align`): a PNG of ground truth, prediction and both overlaid at evenly
spaced frames above the per-frame MPJPE (:func:`comparison_strip`, which training runs also log),
or a GIF/MP4 of ground truth beside the prediction overlaid on it. Given several predictions of
one sequence (``--compare S1 S2 ... GT``: the N draws ``mmar evaluate --samples N --save-samples``
writes), it overlays them on the grey ground truth, each sample's lower body in a colour of its
own, above each sample's lower-body error and the samples' spread (APD) over time
(:func:`samples_strip`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from matplotlib import animation, colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mmar.body.rotations import axis_angle_to_rotmat
from mmar.body.skeleton import GROUPS, JOINT_INDEX, JOINT_NAMES, PARENTS, Skeleton
from mmar.data.amass import SequenceError, load_sequence
from mmar.data.body_model import skeleton_from_model_file
from mmar.utils import atomic_write

BONES = tuple((PARENTS[j], j) for j in range(1, len(PARENTS)))
_SIDE_COLOURS = {"left": "tab:blue", "right": "tab:red"}
BONE_COLOURS = tuple(_SIDE_COLOURS.get(JOINT_NAMES[j].split("_")[0], "0.2") for _, j in BONES)
GREY = ("0.7",) * len(BONES)  # ground truth behind a prediction drawn over it
_LOWER = tuple(j in GROUPS["lower"] for _, j in BONES)  # a bone ending in a lower-body joint
SAMPLE_COLOURS = tuple(colormaps["tab10"].colors)  # sample s: lower body in colour s (mod 10)
ANIMATION_FPS = 20.0  # GIF/MP4 frame rate by default: smooth enough, and small files
HALF_WIDTH = 0.8  # metres shown around the pelvis in the close-up views
_LEFT, _RIGHT = JOINT_INDEX["left_hip"], JOINT_INDEX["right_hip"]
FARTHEST_M = 1e6  # metres: a body with a joint farther from the origin is refused, not drawn


def joint_positions(
    npz_path: str | Path, skeleton: Skeleton | None = None
) -> tuple[np.ndarray, float]:
    """World joint positions ``[N, 22, 3]`` (m, Z-up) of an AMASS-format file, and its frame rate.

    Raises ValueError naming the file when a joint lies beyond :data:`FARTHEST_M` (far beyond any
    capture; from ~1e16 m rounding swallows the body and every view degenerates, which matplotlib
    reports only as "Singular matrix").
    """
    sequence = load_sequence(npz_path)
    skeleton = skeleton or Skeleton.smplh_male()
    local = axis_angle_to_rotmat(torch.from_numpy(sequence.poses))
    _, positions = skeleton.forward_kinematics(local, torch.from_numpy(sequence.trans))
    farthest = float(positions.abs().max()) if positions.numel() else 0.0
    if not farthest <= FARTHEST_M:  # NaN too
        raise ValueError(
            f"{npz_path}: cannot draw: joints reach {farthest:.3g} m from the origin (at most "
            f"{FARTHEST_M:g} m drawable); its trans, or the body model's rest joints, are not in "
            "metres or are corrupt"
        )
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


class _Layer(NamedTuple):
    """One skeleton drawn in a panel: world joints ``[N, 22, 3]``, its bone colours and shadow."""

    positions: np.ndarray
    colours: Sequence[str] = BONE_COLOURS
    shadow: bool = True


# A panel is a label and its layers; the first layer is the one the camera follows.
_Panel = tuple[str, Sequence[_Layer]]


def _draw_panel(ax, layers: Sequence[_Layer], frame: int, top: float) -> list[tuple[list, list]]:
    """Every layer of a panel at ``frame``, boxed around the first; returns each one's artists."""
    artists = [_draw(ax, layer.positions[frame], layer.colours, layer.shadow) for layer in layers]
    _follow(ax, layers[0].positions[frame], top)
    return artists


def _move(artists: tuple[list, list], joints: np.ndarray) -> None:
    bones, shadows = artists
    for (p, j), bone in zip(BONES, bones, strict=True):
        bone.set_data_3d(*joints[[p, j]].T)
    for (p, j), shadow in zip(BONES[: len(shadows)], shadows, strict=True):  # none on overlays
        shadow.set_data_3d(*(joints[[p, j]] * [1.0, 1.0, 0.0]).T)


def _height(panels: Sequence[_Panel]) -> float:
    """The top of every panel's box: above the tallest skeleton drawn anywhere."""
    return (
        max(float(layer.positions[..., 2].max()) for _, layers in panels for layer in layers) + 0.1
    )


def mpjpe_cm(truth: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """Per-frame MPJPE ``[N]`` (cm) of world joints ``[N, 22, 3]``, as the evaluation's ``mpjpe``
    scores it: no alignment, the mean over the joints of the L2 distance."""
    return np.linalg.norm(prediction - truth, axis=-1).mean(axis=-1) * 100.0


def _mpjpe_curve(ax, errors: np.ndarray, fps: float, picked: np.ndarray) -> None:
    """MPJPE over time, the frames drawn above marked on it."""
    times = np.arange(len(errors)) / fps
    ax.plot(times, errors, color="tab:purple", lw=1.5, label=f"mean {errors.mean():.2f} cm")
    ax.axhline(errors.mean(), color="tab:purple", lw=1, ls="--")
    ax.plot(times[picked], errors[picked], "ko", ms=4, label="frames drawn above")
    ax.set(xlabel="time (s)", ylabel="MPJPE (cm)", xlim=(0, max(times[-1], 1 / fps)))
    ax.set_ylim(bottom=0)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)


def comparison_strip(
    truth: np.ndarray, prediction: np.ndarray, fps: float, out: Path, title: str, frames: int = 6
) -> Path:
    """Ground truth, prediction, and both overlaid (truth grey), in three rows at evenly spaced
    frames of one sequence (``[N, 22, 3]`` each, frame k at ``k / fps``, in one world), every panel
    from one camera and titled with its frame's MPJPE; below, MPJPE over time. Writes a PNG."""
    if truth.shape != prediction.shape:
        raise ValueError(f"truth {truth.shape} and prediction {prediction.shape} differ in shape")
    errors = mpjpe_cm(truth, prediction)
    picked = _pick(len(truth), frames)
    rows: tuple[_Panel, ...] = (
        ("ground truth", [_Layer(truth)]),
        ("prediction", [_Layer(prediction)]),
        ("prediction over ground truth (grey)", [_Layer(truth, GREY, False), _Layer(prediction)]),
    )
    azim, top = _view_azimuth(truth), _height(rows)
    fig = Figure(figsize=(max(2.2 * len(picked), 10), 9.0), layout="constrained")
    FigureCanvasAgg(fig)
    *strips, below = fig.subfigures(len(rows) + 1, 1, height_ratios=(*[1] * len(rows), 0.9))
    for strip, (label, layers) in zip(strips, rows, strict=True):
        strip.suptitle(label, fontsize=10)
        for k, frame in enumerate(picked):
            ax = strip.add_subplot(1, len(picked), k + 1, projection="3d")
            _draw_panel(ax, layers, frame, top)
            _close_up(ax, azim)
            ax.set_title(f"t = {frame / fps:.2f} s, {errors[frame]:.1f} cm", fontsize=9)
    _mpjpe_curve(below.add_subplot(), errors, fps, picked)
    fig.suptitle(title)
    with atomic_write(out) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    return out


def sample_bones(s: int) -> tuple:
    """Bone colours of sample ``s``: its lower body in its own colour, the rest dark grey."""
    return tuple(SAMPLE_COLOURS[s % len(SAMPLE_COLOURS)] if low else "0.35" for low in _LOWER)


def _sample_layers(truth: np.ndarray, samples: np.ndarray) -> list[_Layer]:
    """The grey ground truth under every sample, none with a shadow (they would pile up)."""
    drawn = [_Layer(x, sample_bones(s), False) for s, x in enumerate(samples)]
    return [_Layer(truth, GREY, False), *drawn]


def lower_apd_cm(samples: np.ndarray) -> np.ndarray:
    """Per-frame APD of the lower body ``[N]`` (cm) of samples ``[S, N, 22, 3]``, as the
    evaluation's ``apd_lower`` scores it before its mean over frames."""
    lower = samples[:, :, list(GROUPS["lower"])]
    pairs = [(i, j) for i in range(len(samples)) for j in range(i + 1, len(samples))]
    distances = [np.linalg.norm(lower[i] - lower[j], axis=-1).mean(axis=-1) for i, j in pairs]
    return np.mean(distances, axis=0) * 100.0


def samples_strip(
    truth: np.ndarray, samples: np.ndarray, fps: float, out: Path, title: str, frames: int = 6
) -> Path:
    """N samples ``[S, N, 22, 3]`` of one sequence over its grey ground truth ``[N, 22, 3]`` at
    evenly spaced frames, each sample's lower body in its colour; below, each sample's lower-body
    error (its colour) and the samples' lower-body APD (black) over time. Writes a PNG."""
    if samples.ndim != 4 or len(samples) < 2 or samples.shape[1:] != truth.shape:
        raise ValueError(
            f"samples {samples.shape} must be at least 2 bodies of the ground truth's shape "
            f"{truth.shape}"
        )
    picked = _pick(len(truth), frames)
    layers = _sample_layers(truth, samples)
    azim, top = _view_azimuth(truth), _height([("", layers)])
    apd = lower_apd_cm(samples)
    fig = Figure(figsize=(max(2.2 * len(picked), 10), 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    strip, below = fig.subfigures(2, 1, height_ratios=(1.2, 1))
    strip.suptitle(
        f"{len(samples)} samples over the ground truth (grey), lower bodies in colour", fontsize=10
    )
    for k, frame in enumerate(picked):
        ax = strip.add_subplot(1, len(picked), k + 1, projection="3d")
        _draw_panel(ax, layers, frame, top)
        _close_up(ax, azim)
        ax.set_title(f"t = {frame / fps:.2f} s, APD {apd[frame]:.1f} cm", fontsize=9)
    ax = below.add_subplot()
    times = np.arange(len(truth)) / fps
    lower = list(GROUPS["lower"])
    for s, sample in enumerate(samples):
        error = np.linalg.norm(sample[:, lower] - truth[:, lower], axis=-1).mean(axis=-1) * 100
        ax.plot(
            times, error, color=SAMPLE_COLOURS[s % len(SAMPLE_COLOURS)], lw=1, label=f"sample {s}"
        )
    ax.plot(times, apd, color="k", lw=2, label=f"lower-body APD, mean {apd.mean():.2f} cm")
    ax.set(xlabel="time (s)", ylabel="lower body (cm)", xlim=(0, max(times[-1], 1 / fps)))
    ax.set_ylim(bottom=0)
    ax.legend(loc="best", fontsize=7, ncols=2)
    ax.grid(alpha=0.3)
    fig.suptitle(title)
    with atomic_write(out) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    return out


def _animation(
    panels: Sequence[_Panel],
    fps: float,
    out: Path,
    frames: int | None,
    caption: Callable[[int], str],
) -> None:
    """The panels side by side, played in real time; ``caption(frame)`` titles each image."""
    writer_name = "pillow" if out.suffix.lower() == ".gif" else "ffmpeg"
    if not animation.writers.is_available(writer_name):
        need = "Pillow" if writer_name == "pillow" else "ffmpeg on PATH"
        raise RuntimeError(f"{out}: writing {out.suffix} needs {need}, which is not available")
    lead = panels[0][1][0].positions  # frames and camera follow the first panel's first layer
    length = len(lead)
    count = length if frames is None else frames
    picked = _pick(length, min(count, round(length * ANIMATION_FPS / fps)))
    rate = len(picked) * fps / length  # keeps real-time playback
    fig = Figure(figsize=(4 * len(panels), 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    azim, top = _view_azimuth(lead), _height(panels)
    drawn = []
    for k, (label, layers) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1, projection="3d")
        _close_up(ax, azim)
        ax.plot(*(layers[0].positions[:, 0] * [1, 1, 0]).T, color="0.85", lw=1)
        ax.set_title(label, fontsize=9)
        drawn.append((ax, layers, _draw_panel(ax, layers, picked[0], top)))

    def update(k: int) -> None:
        for ax, layers, artists in drawn:
            for layer, artist in zip(layers, artists, strict=True):
                _move(artist, layer.positions[picked[k]])
            _follow(ax, layers[0].positions[picked[k]], top)
        fig.suptitle(caption(int(picked[k])), fontsize=9)

    movie = animation.FuncAnimation(fig, update, frames=len(picked))
    with atomic_write(out) as tmp:
        movie.save(tmp, writer=animation.writers[writer_name](fps=rate), dpi=80)


def _output(out_path: str | Path, frames: int | None) -> tuple[Path, bool]:
    """The output path and whether it is a still (PNG) rather than an animation (GIF/MP4)."""
    out = Path(out_path)
    if out.suffix.lower() not in (".png", ".gif", ".mp4"):
        raise ValueError(f"{out}: unknown output type {out.suffix!r} (use .png, .gif or .mp4)")
    if frames is not None and frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    return out, out.suffix.lower() == ".png"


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
    out, still = _output(out_path, frames)
    positions, fps = joint_positions(npz_path, skeleton)
    title = f"{Path(npz_path).name}: {len(positions)} frames at {fps:g} Hz"
    if still:
        _filmstrip(positions, fps, out, 8 if frames is None else frames, title)
    else:
        _animation(
            [("", [_Layer(positions)])], fps, out, frames, lambda f: f"{title}\nt = {f / fps:.2f} s"
        )
    return out


def common_frames(pred_count: int, pred_fps: float, gt_count: int, gt_fps: float) -> np.ndarray:
    """For each prediction frame ``i`` whose time ``i / pred_fps`` lies within the ground truth's
    span ``[0, (gt_count - 1) / gt_fps]``, the index of the ground-truth frame nearest in time
    (ties to the later one); their number is the number of common frames."""
    # A hair of slack, so that 1/60 s steps land on 1/120 s frames despite float rounding.
    count = min(pred_count, int(np.floor((gt_count - 1) * pred_fps / gt_fps + 1e-9)) + 1)
    nearest = np.floor(np.arange(count) * gt_fps / pred_fps + 0.5).astype(int)
    return nearest.clip(0, gt_count - 1)


class Aligned(NamedTuple):
    """Ground truth and prediction ``[M, 22, 3]`` on common frame times ``k / fps``."""

    truth: np.ndarray
    prediction: np.ndarray
    fps: float  # the prediction's frame rate


def align(pred_path: str | Path, gt_path: str | Path, skeleton: Skeleton | None = None) -> Aligned:
    """Pose both AMASS-format files and put them on the prediction's frame times (frame 0 of each
    is time 0) that lie within the ground truth's span, each matched with the ground-truth frame
    nearest in time (no interpolation: every pose drawn and scored is one the file holds).

    Raises ValueError naming both files when they share fewer than two frame times, i.e. overlap
    in no stretch of time.
    """
    prediction, pred_fps = joint_positions(pred_path, skeleton)
    truth, gt_fps = joint_positions(gt_path, skeleton)
    nearest = common_frames(len(prediction), pred_fps, len(truth), gt_fps)
    if len(nearest) < 2:
        raise ValueError(
            f"{pred_path} ({len(prediction)} frames at {pred_fps:g} Hz) and {gt_path} "
            f"({len(truth)} frames at {gt_fps:g} Hz) overlap in no stretch of time"
        )
    return Aligned(truth[nearest], prediction[: len(nearest)], pred_fps)


def compare(
    pred_path: str | Path,
    gt_path: str | Path,
    out_path: str | Path,
    frames: int | None = None,
    skeleton: Skeleton | None = None,
) -> Path:
    """Draw the prediction ``pred_path`` against its ground truth ``gt_path`` (both AMASS-format,
    any frame rates; aligned by :func:`align`) into ``out_path``; returns the path.

    ``.png``: :func:`comparison_strip` (``frames`` panels a row, default 6); ``.gif``/``.mp4``:
    ground truth, and prediction over grey ground truth, side by side in real time (``frames``
    images, default ~20 fps), titled with each frame's MPJPE.
    """
    out, still = _output(out_path, frames)
    pair = align(pred_path, gt_path, skeleton)
    errors = mpjpe_cm(pair.truth, pair.prediction)
    names = f"{Path(pred_path).name} (prediction) vs {Path(gt_path).name} (ground truth)"
    span = f"{len(errors)} frames at {pair.fps:g} Hz"
    if still:
        title = f"{names}: mean MPJPE {errors.mean():.2f} cm over {span}"
        return comparison_strip(
            pair.truth, pair.prediction, pair.fps, out, title, 6 if frames is None else frames
        )
    panels = (
        ("ground truth", [_Layer(pair.truth)]),
        (
            "prediction over ground truth (grey)",
            [_Layer(pair.truth, GREY, False), _Layer(pair.prediction)],
        ),
    )

    def caption(frame: int) -> str:
        return f"{names}\nt = {frame / pair.fps:.2f} s, MPJPE {errors[frame]:.1f} cm"

    _animation(panels, pair.fps, out, frames, caption)
    return out


def compare_samples(
    pred_paths: Sequence[str | Path],
    gt_path: str | Path,
    out_path: str | Path,
    frames: int | None = None,
    skeleton: Skeleton | None = None,
) -> Path:
    """Draw N >= 2 predictions of one sequence (its samples) over their ground truth ``gt_path``
    into ``out_path``, each aligned by :func:`align`: ``.png`` is :func:`samples_strip`;
    ``.gif``/``.mp4`` plays them overlaid on the grey ground truth."""
    out, still = _output(out_path, frames)
    if len(pred_paths) < 2:
        raise ValueError(f"samples: give at least 2 predictions, got {len(pred_paths)}")
    pairs = [align(path, gt_path, skeleton) for path in pred_paths]
    spans = [
        f"{Path(x).name}: {len(p.truth)} frames at {p.fps:g} Hz"
        for x, p in zip(pred_paths, pairs, strict=True)
    ]
    if len({(len(p.truth), p.fps) for p in pairs}) > 1:
        raise ValueError(
            f"the samples differ in frames or rate, unlike draws of one sequence: {'; '.join(spans)}"
        )
    truth, fps = pairs[0].truth, pairs[0].fps
    samples = np.stack([p.prediction for p in pairs])
    apd = lower_apd_cm(samples)
    named = Path(gt_path).parent.name + "/" + Path(gt_path).name  # saved draws: the sequence
    title = (f"{len(samples)} samples against {named}: lower-body APD {apd.mean():.2f} cm "
             f"over {len(truth)} frames at {fps:g} Hz")  # fmt: skip
    if still:
        return samples_strip(truth, samples, fps, out, title, 6 if frames is None else frames)
    layers = _sample_layers(truth, samples)

    def caption(frame: int) -> str:
        return f"{title}\nt = {frame / fps:.2f} s, lower-body APD {apd[frame]:.1f} cm"

    _animation([("samples over ground truth (grey)", layers)], fps, out, frames, caption)
    return out


USAGE = """\
mmar visualize NPZ --out OUT [--frames N] [--model MODEL]
       mmar visualize --compare PRED GT --out OUT [--frames N] [--model MODEL]
       mmar visualize --compare SAMPLE1 SAMPLE2 [SAMPLE ...] GT --out OUT [--frames N]"""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mmar visualize",
        usage=USAGE,
        description=(
            "Draw an AMASS-format motion file as a skeleton; or, with --compare, a prediction "
            "against its ground truth: side by side and overlaid at the prediction's frame times "
            "(each matched with the nearest ground-truth frame), with per-frame MPJPE."
        ),
    )
    parser.add_argument(
        "npz", type=Path, nargs="?", metavar="NPZ", help="AMASS-format motion file to draw"
    )
    parser.add_argument(
        "--compare",
        type=Path,
        nargs="+",
        metavar="FILE",
        help="PRED GT: draw prediction PRED against ground truth GT (AMASS-format, any frame "
        "rates); SAMPLE1 SAMPLE2 ... GT: several samples of one sequence overlaid on it",
    )
    parser.add_argument("--out", type=Path, required=True, help="output .png, .gif or .mp4")
    parser.add_argument(
        "--frames",
        type=int,
        metavar="N",
        help="frames to draw (PNG: panels a row; GIF/MP4: images)",
    )
    parser.add_argument("--model", type=Path, help="SMPL-H model.npz (default: built-in skeleton)")
    return parser


def cli(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    too_few = args.compare is not None and len(args.compare) < 2
    if (args.npz is None) == (args.compare is None) or too_few:
        parser.error("give one motion file NPZ, or --compare PRED GT (or SAMPLE1 SAMPLE2 ... GT)")
    try:
        skeleton = None if args.model is None else skeleton_from_model_file(args.model)
        if args.compare is None:
            print(visualize(args.npz, args.out, args.frames, skeleton))
        elif len(args.compare) == 2:
            print(compare(*args.compare, args.out, args.frames, skeleton))
        else:
            *samples, gt = args.compare
            print(compare_samples(samples, gt, args.out, args.frames, skeleton))
    except (SequenceError, ValueError, RuntimeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0
