"""Small AMASS-format files for data tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmar.data.amass import save_sequence


def smooth_motion(frames: int, seed: int = 0, scale: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random motion: body axis-angle (frames, 66) and a walking-like translation."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, frames)[:, None]
    phase, amp = rng.uniform(0, 2 * np.pi, 66), rng.uniform(0, scale, 66)
    poses = amp * np.sin(t + phase)
    poses[:, :3] += [np.pi / 2, 0, 0]  # Y-up body into the Z-up AMASS world
    trans = np.concatenate(
        [0.01 * np.arange(frames)[:, None], np.zeros((frames, 1)), np.ones((frames, 1))], 1
    )
    return poses, trans


def write_motion(path: Path, frames: int = 50, fps: float = 120.0, seed: int = 0) -> Path:
    poses, trans = smooth_motion(frames, seed)
    save_sequence(path, poses, trans, fps)
    return path
