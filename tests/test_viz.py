"""The skeleton visualiser: PNG filmstrips and GIFs drawn from AMASS-format files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence

from mmar import viz
from mmar.data import bvh
from mmar.data.amass import save_sequence

FRAMES, FPS = 30, 60.0


@pytest.fixture
def stroll(tmp_path):
    """Half a second of an AMASS-style standing body sliding along -y, the left knee swinging."""
    poses = np.zeros((FRAMES, 22, 3))
    poses[:, 0, 0] = np.pi / 2  # SMPL's Y-up body stood up in the Z-up world: it faces -y
    poses[:, 4, 0] = 0.6 * np.sin(np.linspace(0, 2 * np.pi, FRAMES))
    trans = np.zeros((FRAMES, 3))
    trans[:, 1], trans[:, 2] = -np.linspace(0, 0.7, FRAMES), 1.2
    path = tmp_path / "stroll_poses.npz"
    save_sequence(path, poses, trans, FPS)
    return path


def _has_colour(image: Image.Image, rgb: tuple[int, int, int]) -> bool:
    pixels = np.asarray(image.convert("RGB"), dtype=int)
    return bool((np.abs(pixels - rgb).sum(-1) < 30).any())


def test_png_filmstrip_draws_both_sides(stroll, tmp_path):
    out = viz.visualize(stroll, tmp_path / "strip.png", frames=4)
    with Image.open(out) as image:
        assert image.format == "PNG" and image.width > 800 and image.height > 400
        assert _has_colour(image, (31, 119, 180)) and _has_colour(image, (214, 39, 40))


def test_gif_plays_in_real_time(stroll, tmp_path):
    out = viz.visualize(stroll, tmp_path / "clip.gif", frames=5)
    with Image.open(out) as image:
        assert image.format == "GIF" and image.n_frames == 5
        durations, frames = [], []
        for k in range(image.n_frames):
            image.seek(k)
            durations.append(image.info["duration"])
            frames.append(np.asarray(image.convert("RGB")))
    assert sum(durations) == pytest.approx(1000 * FRAMES / FPS, rel=0.1)
    assert not np.array_equal(frames[0], frames[-1])  # the body moved


def test_facing_of_a_standing_amass_body(stroll):
    positions, fps = viz.joint_positions(stroll)
    assert fps == FPS and positions.shape == (FRAMES, 22, 3)
    np.testing.assert_allclose(viz.facing(positions), [[0.0, -1.0]] * FRAMES, atol=0.05)


def test_clear_errors(stroll, tmp_path, monkeypatch, capsys):
    with pytest.raises(ValueError, match=r"unknown output type '\.avi'"):
        viz.visualize(stroll, tmp_path / "clip.avi")
    monkeypatch.setattr(viz.animation.writers, "is_available", lambda name: name != "ffmpeg")
    with pytest.raises(RuntimeError, match="needs ffmpeg"):
        viz.visualize(stroll, tmp_path / "clip.mp4")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert viz.cli([str(tmp_path / "junk.npz"), "--out", str(tmp_path / "junk.png")]) == 1
    assert capsys.readouterr().err.startswith(f"error: {tmp_path / 'junk.npz'}: not ")
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.mp4"))


def test_cli_on_an_imported_cmu_clip(shared_dir, tmp_path, capsys):
    clip = shared_dir / "mocap" / "cmu" / "16_27.bvh"
    if not clip.is_file():
        pytest.skip(f"{clip} not found")
    npz = tmp_path / "16_27_poses.npz"
    bvh.import_bvh(clip, npz, fps=60)
    out = tmp_path / "16_27.png"
    assert viz.cli([str(npz), "--out", str(out), "--frames", "3"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    with Image.open(out) as image:
        assert image.format == "PNG" and _has_colour(image, (214, 39, 40))


GT_FPS, SHIFT = 120.0, 0.05  # the prediction: every 2nd frame (60 Hz), 5 cm along +x


def _walk() -> tuple[np.ndarray, np.ndarray]:
    """Two seconds of a synthetic walk at 120 Hz: 241 frames, t = 0 to 2 s."""
    from mmar.data.synthetic import synthesize_take
    from mmar.data.synthetic_motions import Segment, Style

    rng = np.random.default_rng(0)
    return synthesize_take(rng, Style.sample(rng), (Segment("walk", 0.0, 2.0),), GT_FPS)


@pytest.fixture(scope="module")
def walk_files(tmp_path_factory) -> dict[str, Path]:
    """``gt`` (the walk at 120 Hz), ``short_gt`` (its first 120 frames), ``pred`` (60 Hz, shifted)."""
    poses, trans = _walk()
    folder = tmp_path_factory.mktemp("walk")
    files = {name: folder / f"{name}_poses.npz" for name in ("gt", "short_gt", "pred")}
    save_sequence(files["gt"], poses, trans, GT_FPS)
    save_sequence(files["short_gt"], poses[:120], trans[:120], GT_FPS)
    save_sequence(files["pred"], poses[::2], trans[::2] + np.array([SHIFT, 0.0, 0.0]), GT_FPS / 2)
    return files


@pytest.mark.parametrize(
    ("gt", "common"),
    [("gt", 121), ("short_gt", 60)],  # 121 times to 2 s; to 119/120 s: 0 to 59/60 s
)
def test_alignment_scores_the_shift_on_every_common_frame(walk_files, gt, common):
    pair = viz.align(walk_files["pred"], walk_files[gt])
    assert pair.fps == GT_FPS / 2 and pair.truth.shape == pair.prediction.shape == (common, 22, 3)
    np.testing.assert_allclose(viz.mpjpe_cm(pair.truth, pair.prediction), 100 * SHIFT, atol=1e-6)


def test_common_frames_take_the_nearest_ground_truth_frame():
    np.testing.assert_array_equal(viz.common_frames(5, 60.0, 9, 120.0), [0, 2, 4, 6, 8])
    np.testing.assert_array_equal(viz.common_frames(9, 60.0, 4, 30.0), [0, 1, 1, 2, 2, 3, 3])
    np.testing.assert_array_equal(viz.common_frames(3, 40.0, 100, 60.0), [0, 2, 3])


def test_compare_png_has_three_rows_and_the_mpjpe_curve(walk_files, tmp_path):
    out = viz.compare(walk_files["pred"], walk_files["gt"], tmp_path / "compare.png")
    assert out.stat().st_size > 50_000
    with Image.open(out) as image:
        assert image.format == "PNG" and image.size == (1056, 720)  # 6 panels of 2.2 in, 80 dpi
        assert _has_colour(image, (31, 119, 180)) and _has_colour(image, (214, 39, 40))
        assert _has_colour(image, (179, 179, 179))  # the grey ground truth under the prediction


def test_compare_gif_plays_both_panels_in_real_time(walk_files, tmp_path):
    out = viz.compare(walk_files["pred"], walk_files["gt"], tmp_path / "compare.gif", frames=6)
    with Image.open(out) as image:
        frames = [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(image)]
        durations = []
        for k in range(image.n_frames):
            image.seek(k)
            durations.append(image.info["duration"])
    assert len(frames) == 6 and frames[0].shape == (352, 640, 3)  # two 4 x 4.4 in panels
    assert sum(durations) == pytest.approx(1000 * 121 / 60, rel=0.1)
    assert not np.array_equal(frames[0], frames[-1])


def test_compare_cli(walk_files, tmp_path, capsys):
    out = tmp_path / "cli.png"
    argv = ["--compare", str(walk_files["pred"]), str(walk_files["gt"]), "--out", str(out)]
    assert viz.cli([*argv, "--frames", "3"]) == 0
    assert capsys.readouterr().out.strip() == str(out) and out.is_file()
    with pytest.raises(SystemExit) as exit_:
        viz.cli(["--help"])
    usage = capsys.readouterr().out
    assert exit_.value.code == 0 and "--compare PRED GT" in usage and "NPZ --out OUT" in usage
    with pytest.raises(SystemExit) as exit_:  # a motion file and --compare at once
        viz.cli([str(walk_files["gt"]), *argv])
    assert exit_.value.code == 2 and "--compare PRED GT" in capsys.readouterr().err


def test_compare_refuses_files_without_common_times(walk_files, tmp_path, monkeypatch, capsys):
    """A 25 ms ground truth (4 frames at 120 Hz) and a 30 Hz prediction share only t = 0."""
    poses, trans = _walk()
    blip, slow = tmp_path / "blip_poses.npz", tmp_path / "slow_poses.npz"
    save_sequence(blip, poses[:4], trans[:4], GT_FPS)
    save_sequence(slow, poses[::4], trans[::4], GT_FPS / 4)
    with pytest.raises(ValueError, match=rf"{slow} .* and {blip} .* overlap in no stretch"):
        viz.compare(slow, blip, tmp_path / "none.png")
    missing = tmp_path / "missing.npz"
    for pred, gt in ((slow, blip), (missing, walk_files["gt"])):
        argv = ["--compare", str(pred), str(gt), "--out", str(tmp_path / "none.gif")]
        assert viz.cli(argv) == 1
        err = capsys.readouterr().err
        assert err.startswith("error: ") and "Traceback" not in err and str(pred) in err
    assert "no such file" in err
    monkeypatch.setattr(viz.animation.writers, "is_available", lambda name: name != "ffmpeg")
    with pytest.raises(RuntimeError, match="needs ffmpeg"):
        viz.compare(walk_files["pred"], walk_files["gt"], tmp_path / "none.mp4")
    assert not list(tmp_path.glob("none.*"))


SAMPLE_RGB = ((31, 119, 180), (255, 127, 14), (44, 160, 44))  # tab10: samples 0, 1, 2


def _samples(walk_files, folder: Path, count: int) -> list[Path]:
    """``count`` draws of the walk at 60 Hz, the lower body of sample s lifted by s cm."""
    poses, trans = _walk()
    paths = []
    for s in range(count):
        path = folder / f"sample_{s}.npz"
        save_sequence(path, poses[::2], trans[::2] + np.array([0.0, 0.0, 0.01 * s]), GT_FPS / 2)
        paths.append(path)
    return paths


def test_samples_are_overlaid_with_their_lower_bodies_in_colour(walk_files, tmp_path):
    two, three = (_samples(walk_files, tmp_path, n) for n in (2, 3))
    out2 = viz.compare_samples(two, walk_files["gt"], tmp_path / "two.png", frames=3)
    out3 = viz.compare_samples(three, walk_files["gt"], tmp_path / "three.png", frames=3)
    with Image.open(out2) as a, Image.open(out3) as b:
        assert a.format == b.format == "PNG" and a.size == b.size
        assert _has_colour(a, SAMPLE_RGB[1]) and not _has_colour(a, SAMPLE_RGB[2])
        assert _has_colour(b, SAMPLE_RGB[2]) and _has_colour(b, (179, 179, 179))  # grey truth
        assert not np.array_equal(np.asarray(a), np.asarray(b))


def test_lower_body_apd_per_frame_is_the_mean_over_pairs():
    truth = np.zeros((4, 22, 3))
    up, side = np.array([0.0, 0.0, 0.03]), np.array([0.0, 0.04, 0.0])
    samples = np.stack([truth, truth + up, truth + side])
    # pairs: 3 cm, 4 cm, and 5 cm apart (the 3-4-5 triangle)
    np.testing.assert_allclose(viz.lower_apd_cm(samples), [4.0] * 4, rtol=1e-12)
    bones = viz.sample_bones(1)
    assert bones.count(viz.SAMPLE_COLOURS[1]) == 8  # the bones ending in a lower joint


def test_samples_cli_and_its_errors(walk_files, tmp_path, capsys):
    paths = _samples(walk_files, tmp_path, 3)
    out = tmp_path / "samples.gif"
    argv = ["--compare", *map(str, paths), str(walk_files["gt"]), "--out", str(out)]
    assert viz.cli([*argv, "--frames", "3"]) == 0 and out.is_file()
    with Image.open(out) as image:
        assert image.n_frames == 3
    short, _ = _walk()
    save_sequence(tmp_path / "short.npz", short[:100:2], np.zeros((50, 3)), GT_FPS / 2)
    bad = ["--compare", str(paths[0]), str(tmp_path / "short.npz"), str(walk_files["gt"])]
    assert viz.cli([*bad, "--out", str(tmp_path / "bad.png")]) == 1
    assert "differ in frames or rate" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        viz.cli(["--compare", str(paths[0]), "--out", str(out)])
    assert exit_.value.code == 2 and "SAMPLE1 SAMPLE2 ... GT" in capsys.readouterr().err
