"""Motion statistics: each measures what it says, and the synthetic set sits in the clips' band."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from mmar.bench import cli as bench_cli
from mmar.data.synthetic import SyntheticConfig, synthesize_take
from mmar.data.synthetic_motions import Segment, Style
from mmar.eval import motion_statistics as ms

T = 240  # 4 s at 60 fps


def _standing(trans: np.ndarray | None = None) -> dict[str, float]:
    """The rest pose, feet on z = 0, moved by ``trans`` (default: still)."""
    poses = np.zeros((T, 22, 3))
    trans = np.zeros((T, 3)) if trans is None else trans
    return ms.sequence_statistics(poses, trans)


def test_a_still_body_is_smooth_and_planted():
    stats = _standing()
    assert stats["jitter"] == stats["speed"] == stats["acceleration"] == stats["roughness"] == 0.0
    assert stats["leg_range"] == stats["arm_range"] == 0.0 and stats["foot_contact"] == 1.0


def test_spectra_and_speed_of_a_sinusoid():
    t = np.arange(T) / ms.FPS
    slow = _standing(np.stack([0.1 * np.sin(2 * np.pi * 1.5 * t), 0 * t, 0 * t], 1))
    fast = _standing(np.stack([0.01 * np.sin(2 * np.pi * 10.0 * t), 0 * t, 0 * t], 1))
    assert slow["velocity_centroid"] == pytest.approx(1.5, rel=0.05)
    assert slow["velocity_above_5hz"] < 0.01 < 0.99 < fast["velocity_above_5hz"]
    # Mean speed of every joint = mean |0.1 * 2 pi f cos|: 0.2 pi f * 2 / pi = 0.4 f.
    assert slow["speed"] == pytest.approx(0.4 * 1.5, rel=0.02)
    for stats, amplitude, hz in ((slow, 0.1, 1.5), (fast, 0.01, 10.0)):
        # Every joint moves with the root: the jerk of the one-dimensional signal itself.
        jerk = np.abs(np.diff(amplitude * np.sin(2 * np.pi * hz * t), 3)) * ms.FPS**3
        assert stats["jitter"] == pytest.approx(jerk.mean(), rel=1e-9)


def test_a_sliding_body_has_no_foot_contact():
    gliding = np.zeros((T, 3))
    gliding[:, 0] = np.arange(T) / ms.FPS  # 1 m/s, feet on the floor
    assert _standing(gliding)["foot_contact"] == 0.0


def test_too_short_a_sequence_is_refused():
    with pytest.raises(ValueError, match="8 frames"):
        ms.sequence_statistics(np.zeros((5, 22, 3)), np.zeros((5, 3)))


def test_jumping_leaves_the_floor_and_walking_moves():
    rng = np.random.default_rng(0)
    style = Style.sample(rng)
    takes = {}
    for kind in ("walk", "jump", "idle"):
        poses, trans = synthesize_take(rng, style, (Segment(kind, 0.0, 4.0),), 120.0)
        takes[kind] = ms.sequence_statistics(poses[::2, :66].reshape(-1, 22, 3), trans[::2])
    assert takes["walk"]["speed"] > 3 * takes["idle"]["speed"]
    assert takes["jump"]["foot_contact"] < 0.95 < takes["idle"]["foot_contact"]


def test_synthetic_set_is_within_the_band_of_the_cmu_clips(cmu_dir, tmp_path):
    """The whole default set, through the benchmark: every median in its band (docs/synthetic.md)."""
    code = bench_cli(["motion", "--clips", str(cmu_dir), "--out", str(tmp_path)])
    record = json.loads((tmp_path / "motion.json").read_text())
    clips = pd.DataFrame.from_dict(record["clip_statistics"], orient="index")
    assert len(clips) == 7 and np.isfinite(clips.to_numpy()).all()
    # The band is the clips' own spread: wide where they disagree, not tuned to one measurement.
    assert clips["jitter"].min() < 100 and clips["jitter"].max() > 1000
    outside = [k for k, row in record["comparison"].items() if not row["within"]]
    assert code == 0 and record["ok"] and not outside, outside
    assert record["synthetic"]["takes"] == SyntheticConfig().takes


def test_band_targets_the_lower_half_of_the_clips_jitter():
    clips = pd.DataFrame({name: [1.0, 2.0, 9.0] for name in ms.UNITS})
    limits = ms.band(clips)
    assert limits.loc["jitter"].tolist() == [1.0, 2.0] and limits.loc["speed"].tolist() == [
        1.0,
        9.0,
    ]
    synthetic = pd.DataFrame({name: [3.0] for name in ms.UNITS})
    within = ms.compare(synthetic, clips)["within"]
    rough = ["jitter", "roughness"]
    assert not within[rough].any() and within.drop(rough).all()


def test_bench_needs_clips(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no \.bvh clips"):
        list(ms.cmu_clips(tmp_path))
