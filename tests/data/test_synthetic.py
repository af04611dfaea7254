"""The synthetic motion set: AMASS-format, deterministic, physically plausible and learnable."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from mmar.body import GROUPS, Skeleton
from mmar.body.rotations import axis_angle_to_rotmat
from mmar.data.amass import frame_stride, load_sequence
from mmar.data.features import compute_features
from mmar.data.synthetic import SUBSET, SyntheticConfig, synthesize_take, write_synthetic_amass
from mmar.data.synthetic_motions import KINDS, Segment, Style

FPS = 120.0
CONFIG = SyntheticConfig(subjects=6, takes_per_subject=6, seconds=(4.0, 5.0), seed=0)
FEET = [7, 8, 10, 11]  # ankles and balls of the feet


def _positions(poses: np.ndarray, trans: np.ndarray) -> np.ndarray:
    aa = torch.from_numpy(np.ascontiguousarray(poses[:, :66]).reshape(-1, 22, 3))
    rot = axis_angle_to_rotmat(aa)
    return Skeleton.smplh_male().forward_kinematics(rot, torch.from_numpy(trans))[1].numpy()


def _take(kind: str, seed: int = 0, seconds: float = 4.0):
    """One take of a single motion kind: (poses [N, 156], trans [N, 3], world joints [N, 22, 3])."""
    rng = np.random.default_rng(seed)
    poses, trans = synthesize_take(rng, Style.sample(rng), (Segment(kind, 0.0, seconds),), FPS)
    return poses, trans, _positions(poses, trans)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    lists = write_synthetic_amass(root, CONFIG)
    sequences = {path: load_sequence(root / path) for paths in lists.values() for path in paths}
    positions = {p: _positions(s.poses.reshape(-1, 66), s.trans) for p, s in sequences.items()}
    return root, lists, sequences, positions


def test_tree_is_amass_and_split_by_take(written):
    root, lists, sequences, _ = written
    on_disk = sorted(str(p.relative_to(root)) for p in root.glob(f"{SUBSET}/*/*_poses.npz"))
    assert sorted(lists["train"] + lists["test"]) == on_disk and len(on_disk) == CONFIG.takes
    assert not set(lists["train"]) & set(lists["test"])
    assert len(lists["test"]) == round(CONFIG.takes * CONFIG.test_fraction)
    for split, paths in lists.items():
        assert (root / "splits" / f"{split}.txt").read_text() == "".join(f"{p}\n" for p in paths)
    subjects = {split: [p.split("/")[1] for p in paths] for split, paths in lists.items()}
    assert max(subjects["test"].count(s) for s in subjects["test"]) <= 2  # spread over subjects
    assert len(set(subjects["train"])) == CONFIG.subjects
    for seq in sequences.values():
        assert seq.source_fps == FPS and frame_stride(seq.source_fps) == 2 and seq.gender == "male"
        assert seq.poses.shape[1:] == (22, 3) and len(seq.poses) >= 4 * FPS
        assert not np.load(seq.path)["poses"][:, 66:].any()  # hands are zero


def test_deterministic_idempotent_and_replaced_on_a_new_config(written, tmp_path):
    root, lists, _, _ = written
    assert write_synthetic_amass(tmp_path / "again", CONFIG) == lists
    for path in lists["train"] + lists["test"]:
        assert (tmp_path / "again" / path).read_bytes() == (root / path).read_bytes()
    stamps = [(root / p).stat().st_mtime_ns for p in ("synthetic.json", lists["train"][0])]
    assert write_synthetic_amass(root, CONFIG) == lists
    assert [(root / p).stat().st_mtime_ns for p in ("synthetic.json", lists["train"][0])] == stamps

    other = SyntheticConfig(subjects=1, takes_per_subject=2, seconds=(2.0, 2.0), seed=1)
    relisted = write_synthetic_amass(tmp_path / "again", other)
    files = sorted(str(p.relative_to(tmp_path / "again")) for p in tmp_path.rglob("again/**/*.npz"))
    assert files == sorted(relisted["train"] + relisted["test"]) and len(files) == 2


def test_synthesize_take_is_seeded():
    plan = (Segment("walk", 0.0, 2.0), Segment("jump", 2.0, 4.0))
    style = Style.sample(np.random.default_rng(0))
    runs = [synthesize_take(np.random.default_rng(seed), style, plan, FPS) for seed in (3, 3, 4)]
    assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1], strict=True))
    assert not np.allclose(runs[0][0], runs[2][0])
    assert runs[0][0].shape == (481, 156) and runs[0][1].shape == (481, 3)


@pytest.mark.parametrize(
    "bad",
    [dict(subjects=0), dict(seconds=(5.0, 2.0)), dict(seconds=(3.0,)), dict(fps=10.0),
     dict(test_fraction=1.0), dict(subjects=1, takes_per_subject=1), dict(seed=-1)],
)  # fmt: skip
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="synthetic"):
        SyntheticConfig(**bad)


def test_feet_on_the_floor(written):
    for path, pos in written[3].items():
        assert pos[..., 2].min() > -0.02, path
        lowest_foot = pos[:, FEET, 2].min(axis=1)
        assert np.mean(lowest_foot < 0.02) > 0.85, path  # all but jump flights
    for kind in ("walk", "idle", "reach", "crouch"):
        lowest_foot = _take(kind)[2][:, FEET, 2].min(axis=1)
        assert lowest_foot.min() > -0.005 and lowest_foot.max() < 0.01, kind
    assert _take("jump")[2][:, FEET, 2].min(axis=1).max() > 0.05  # a jump leaves the floor


def test_feet_do_not_slide_in_walking():
    _, _, pos = _take("walk", seed=1, seconds=6.0)
    slides = []  # horizontal travel of a foot's lowest point over each stay below 2 cm
    for ankle, ball in ((7, 10), (8, 11)):
        low = np.where(pos[:, ankle, 2] < pos[:, ball, 2], ankle, ball)
        point = pos[np.arange(len(pos)), low, :2]
        contact = pos[:, [ankle, ball], 2].min(axis=1) < 0.02
        step = np.linalg.norm(np.diff(point, axis=0), axis=1) * (contact[1:] & contact[:-1])
        starts = np.flatnonzero(np.diff(contact.astype(int)) == 1)
        slides += [step[a:b].sum() for a, b in itertools.pairwise(starts)]
    # Irregular timing makes a planted foot wobble by a few cm of path (1.4 cm without it; the
    # walking CMU clip 16_27 measures 5.7-8.7 cm this way); a foot sliding at walking pace would
    # travel about 0.6 m per stance.
    assert len(slides) >= 6 and np.median(slides) < 0.04 and max(slides) < 0.06


def test_head_height_follows_posture():
    standing = _take("idle")[2][:, 15, 2]
    assert 1.5 < standing.min() and standing.max() < 1.75
    assert _take("crouch")[2][:, 15, 2].min() < standing.min() - 0.3


def test_joint_limits(written):
    for path, seq in written[2].items():
        knees, elbows = seq.poses[:, [4, 5]], seq.poses[:, [18, 19]]
        assert (knees[..., 0] >= 0).all() and (knees[..., 0] < 2.6).all(), path  # backwards only
        assert np.abs(knees[..., 1:]).max() < 1e-6, path  # a hinge
        assert (elbows[:, 0, 1] <= 0).all() and (elbows[:, 1, 1] >= 0).all(), path  # one way
        assert np.abs(elbows).max() < 2.6 and np.abs(elbows[..., [0, 2]]).max() < 1e-6, path
        assert np.linalg.norm(seq.poses[:, 1:], axis=-1).max() < 2.8, path  # clear of the pi wrap


def test_motion_is_smooth(written):
    for path, pos in written[3].items():
        speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1) * FPS
        acceleration = np.linalg.norm(np.diff(pos, 2, axis=0), axis=-1) * FPS**2
        jerk = np.linalg.norm(np.diff(pos, 3, axis=0), axis=-1) * FPS**3
        # Bounds below the shared CMU clips' maxima at 120 fps (speed 2.1-16 m/s, acceleration
        # 43-1,290 m/s^2, the pelvis' 99th percentile 2.5-163 m/s^2, jerk 8,100-261,000 m/s^3).
        assert speed.max() < 12.0 and acceleration.max() < 1000.0, path
        assert np.percentile(acceleration[:, 0], 99) < 60.0, path  # the pelvis does not jolt
        assert jerk.max() < 120_000.0, path  # a 2.5 cm jump in one frame would exceed this


def test_variety(written):
    names = " ".join(written[1]["train"] + written[1]["test"])
    assert all(kind in names for kind in KINDS)
    walks = [_take("walk", seed=s) for s in range(6)]
    speeds = [np.linalg.norm(np.diff(t[:, :2], axis=0), axis=1).mean() * FPS for _, t, _ in walks]
    assert min(speeds) > 0.3 and max(speeds) - min(speeds) > 0.5
    assert all(np.linalg.norm(t[-1, :2] - t[0, :2]) > 1.0 for _, t, _ in walks)
    left = np.array([p[0, 1, :2] - p[0, 2, :2] for _, _, p in walks])  # hip axis: the facing
    assert np.linalg.norm((left / np.linalg.norm(left, axis=1, keepdims=True)).mean(0)) < 0.8
    assert np.ptp(_take("idle")[1][:, :2], axis=0).max() < 0.3  # standing still stays in place


def _ridge_inputs(seq) -> tuple[np.ndarray, np.ndarray]:
    """Tracker inputs (heading-free where it makes sense, 3 stacked frames) and lower-body 6D."""
    seq = seq.at_60fps()
    f = compute_features(seq.poses, seq.trans, Skeleton.smplh_male(), (15, 20, 21))
    tr, n = f.trackers.astype(np.float64), len(f.trackers)
    forward = np.cross(tr[:, 0, :3], tr[:, 0, 3:6]) * [1.0, 1.0, 0.0]  # the head's third column
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    yaw = np.stack([forward, np.cross(up, forward), up], 1)  # world -> head-heading frame
    hands = np.einsum("tij,tkj->tki", yaw, tr[:, 1:, 12:15] - tr[:, :1, 12:15]).reshape(n, -1)
    deltas = np.einsum("tij,tkj->tki", yaw, tr[:, :, 15:18]).reshape(n, -1)
    frame = np.concatenate([tr[:, :, :12].reshape(n, -1), tr[:, 0, 14:15], hands, deltas], 1)
    stacked = np.concatenate([frame[np.maximum(np.arange(n) - lag, 0)] for lag in (0, 4, 8)], 1)
    return stacked, f.targets[:, list(GROUPS["lower"])].reshape(n, -1).astype(np.float64)


def test_lower_body_is_learnable_from_trackers(written):
    """Head and wrists carry the legs' latent state: a ridge regression beats the mean pose."""
    _, lists, sequences, _ = written
    (x_train, y_train), (x_test, y_test) = (
        map(np.concatenate, zip(*(_ridge_inputs(sequences[p]) for p in lists[s]), strict=True))
        for s in ("train", "test")
    )
    mean, std, y_mean = x_train.mean(0), x_train.std(0) + 1e-6, y_train.mean(0)
    design = (x_train - mean) / std
    gram = design.T @ design + 1000.0 * np.eye(design.shape[1])
    weights = np.linalg.solve(gram, design.T @ (y_train - y_mean))
    predicted = (x_test - mean) / std @ weights + y_mean

    def rmse(pred: np.ndarray, joints=slice(None)) -> float:
        return float(np.sqrt(np.mean((pred - y_test).reshape(len(y_test), -1, 6)[:, joints] ** 2)))

    baseline = np.broadcast_to(y_mean, y_test.shape)
    hips_knees = slice(1, 5)  # GROUPS["lower"] = root, hips, knees, ankles, feet
    assert rmse(predicted) < 0.5 * rmse(baseline)
    assert rmse(predicted, hips_knees) < 0.75 * rmse(baseline, hips_knees)
