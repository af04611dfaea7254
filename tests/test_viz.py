"""The skeleton visualiser: PNG filmstrips and GIFs drawn from AMASS-format files."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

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
