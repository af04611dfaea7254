"""A trained model on new input: mmar.load, whole-recording reconstruction, live streaming.

Streaming is checked as audiocraft checks its streaming modules: frame by frame against the
whole-sequence pass, including the padded start.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

import mmar
from mmar.body import Skeleton
from mmar.body.rotations import axis_angle_to_rotmat
from mmar.config import compose
from mmar.data.features import compute_features
from mmar.data.recording import TrackerPoses, recording_from_body, tracker_names
from mmar.data.synthetic import synthesize_take
from mmar.data.synthetic_motions import Segment, Style
from mmar.pipeline import run
from mmar.reconstructor import LOOKAHEAD
from tests.conftest import REPO, TINY, job_overrides

TOLERANCE = 1e-5  # float32 networks: a batch of one window vs many differs by rounding only


@pytest.fixture(scope="module")
def records(tmp_path_factory) -> dict[str, str]:
    """Run records of three tiny MotionMAR jobs sharing tokenizer and generator."""
    folder = tmp_path_factory.mktemp("runs")
    paths = {}
    for ablation in ("none", "causal_gru", "no_mrn"):
        cfg = compose("train", [*TINY, f"ablation={ablation}", *job_overrides(folder)])
        paths[ablation] = run(cfg)["path"]
    return paths


def _body(kind: str = "walk", seconds: float = 2.0):
    rng = np.random.default_rng(3)
    poses, trans = synthesize_take(rng, Style.sample(rng), (Segment(kind, 0.0, seconds),), 60.0)
    return poses[:, :66].reshape(-1, 22, 3), trans


def _poses(model) -> TrackerPoses:
    poses, trans = _body()
    names = tracker_names(model.tracked_joints)
    return model.poses(recording_from_body(poses, trans, 60.0, model.skeleton, names))


def _streamed(model, poses: TrackerPoses, **options) -> tuple[object, dict[int, object]]:
    stream = model.stream(**options)
    out = {}
    for t in range(len(poses)):
        pose = stream.step(poses.rotation[t], poses.position[t], poses.observed[t])
        if pose is not None:
            out[pose.frame] = pose
    out |= {pose.frame: pose for pose in stream.flush()}
    return stream, out


@pytest.mark.parametrize("ablation", ["no_mrn", "causal_gru"])
def test_a_causal_model_streams_exactly_what_it_reconstructs(records, ablation):
    model = mmar.load(records[ablation])
    assert model.causal
    poses = _poses(model)
    whole = model.reconstruct(poses)
    stream, frames = _streamed(model, poses)
    assert stream.latency == 0 and sorted(frames) == list(range(1, len(poses)))
    for t, pose in frames.items():  # frames 1..19 are the padded start of the online windows
        np.testing.assert_allclose(pose.rotations, whole.rotations[t], atol=TOLERANCE)
        np.testing.assert_allclose(pose.positions, whole.positions[t], atol=TOLERANCE)
    assert len(whole) == len(poses)
    np.testing.assert_array_equal(whole.poses[0], whole.poses[1])  # frame 0 repeats frame 1


def test_the_bidirectional_mrn_streams_within_a_bound_with_its_lookahead(records):
    model = mmar.load(records["none"])
    assert not model.causal
    poses = _poses(model)
    whole = model.reconstruct(poses)
    stream, frames = _streamed(model, poses)
    assert stream.latency == LOOKAHEAD and sorted(frames) == list(range(1, len(poses)))
    error = max(np.abs(p.rotations - whole.rotations[t]).max() for t, p in frames.items())
    # Bounded by the refiner's correction itself: the stream only truncates its context.
    unrefined = dataclasses.replace(model, refiner=None).reconstruct(poses)
    correction = np.abs(whole.rotations - unrefined.rotations).max()
    assert error <= correction + TOLERANCE
    whole_lookahead = _streamed(model, poses, lookahead=len(poses), context=len(poses))[1]
    for t, pose in whole_lookahead.items():  # the whole future and past: the whole-sequence pass
        np.testing.assert_allclose(pose.rotations, whole.rotations[t], atol=TOLERANCE)


def test_reconstructing_the_trackers_of_a_body_places_the_head_on_its_tracker(records):
    model = mmar.load(records["none"])
    poses, trans = _body()
    result = model.reconstruct(recording_from_body(poses, trans, 60.0, model.skeleton))
    truth = compute_features(poses, trans, Skeleton.smplh_male(), model.tracked_joints)
    np.testing.assert_allclose(result.positions[1:, 15], truth.positions[:, 15], atol=1e-5)
    assert result.model == records["none"] and np.isfinite(result.poses).all()
    # pelvis = J_0 + trans: the FK of the written body is the reconstruction
    local = torch.as_tensor(result.poses)
    _, posed = model.skeleton.forward_kinematics(
        axis_angle_to_rotmat(local), torch.as_tensor(result.trans)
    )
    np.testing.assert_allclose(posed.numpy(), result.positions, atol=1e-6)


def test_load_refuses_what_is_not_a_model(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a run record"):
        mmar.load(tmp_path / "nothing")
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(ValueError, match="not a run record"):
        mmar.load(bad)


def test_a_stage_folder_loads_with_its_upstream_stages(records):
    record = json.loads(open(records["none"]).read())
    model = mmar.load(record["stages"]["refiner"]["path"], ["experiment=smoke"])
    poses = _poses(model)
    np.testing.assert_allclose(
        model.reconstruct(poses).rotations, mmar.load(records["none"]).reconstruct(poses).rotations
    )


SAGE_TINY = [
    "model=sage", "experiment=smoke", "prepare.workers=1", "eval.noise=shared",
    *(f"{s}.fit.epochs=1" for s in ("sage_vqvae", "sage_diffusion", "sage_decoder", "sage_refiner")),
    *(t for t in TINY if t.startswith("data.")),
]  # fmt: skip


def test_sage_streams_what_it_reconstructs(tmp_path):
    """SAGE's GRU refiner is causal; with shared noise its predictor is a deterministic map
    (with fresh noise every window is its own sample, so stream and whole draw different ones)."""
    model = mmar.load(run(compose("train", [*SAGE_TINY, *job_overrides(tmp_path)]))["path"])
    assert model.causal
    poses = _poses(model)
    whole = model.reconstruct(poses)
    frames = _streamed(model, poses)[1]
    assert sorted(frames) == list(range(1, len(poses)))
    for t, pose in frames.items():
        np.testing.assert_allclose(pose.rotations, whole.rotations[t], atol=TOLERANCE)


def test_mmar_reconstruct_writes_npz_bvh_and_pictures_and_skips_a_bad_file(records, tmp_path):
    from mmar.data.amass import load_sequence, save_sequence
    from mmar.data.bvh import cli as import_bvh
    from mmar.data.recording import save_recording_csv
    from mmar.reconstruct import cli

    poses, trans = _body()
    inputs = tmp_path / "in"
    save_sequence(inputs / "walk_poses.npz", poses, trans, 60.0)  # a body: trackers and truth
    skeleton = Skeleton.smplh_male()
    save_recording_csv(inputs / "live.csv", recording_from_body(poses, trans, 60.0, skeleton))
    (inputs / "broken.csv").write_text("time,head_px\n0.0,1.0\n")
    out = tmp_path / "out"
    argv = [str(inputs), "--model", records["none"], "--out", str(out), "--bvh", "--no-progress"]
    assert cli([*argv, "--picture", "png"]) == 1  # one bad file: reported, the others written

    made = load_sequence(out / "walk_poses.npz")
    arrays = np.load(out / "walk_poses.npz", allow_pickle=False)
    assert str(arrays["model"]) == records["none"] and str(arrays["source"]).endswith(".npz")
    assert made.source_fps == 60.0 and len(made.poses) == len(poses)
    truth = load_sequence(out / "walk_poses.gt.npz")
    np.testing.assert_allclose(truth.poses, poses)  # the body at the same frames
    live = load_sequence(out / "live.npz")  # the trackers alone give the same body
    np.testing.assert_allclose(live.poses, made.poses, atol=1e-5)
    assert (out / "walk_poses.png").stat().st_size > 10_000 and (out / "live.png").is_file()
    assert not (out / "broken.npz").exists()

    assert import_bvh([str(out / "walk_poses.bvh"), "--out", str(tmp_path / "back"), "--smpl"]) == 0
    back = load_sequence(next((tmp_path / "back").glob("*.npz")))
    angle = _geodesic(back.poses, made.poses)
    assert angle.max() < 1e-4 and np.abs(back.trans - made.trans).max() < 1e-6


def _geodesic(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ra, rb = (axis_angle_to_rotmat(torch.as_tensor(x)) for x in (a, b))
    cos = ((ra.transpose(-1, -2) @ rb).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.arccos(cos.clamp(-1, 1)).numpy()


def test_mmar_reconstruct_on_the_fast_path_gives_the_exact_body(records, tmp_path):
    from mmar.data.amass import load_sequence, save_sequence
    from mmar.reconstruct import cli

    poses, trans = _body()
    save_sequence(tmp_path / "in" / "walk_poses.npz", poses, trans, 60.0)
    bodies = {}
    for precision in ("exact", "fp32"):
        out = tmp_path / precision
        argv = [str(tmp_path / "in"), "--model", records["none"], "--out", str(out)]
        assert cli([*argv, "--precision", precision, "--no-progress"]) == 0
        bodies[precision] = load_sequence(out / "walk_poses.npz")
    # the fast float32 path decodes the exact one's 6D to 1e-5 (tests/models/test_fast.py);
    # the refiner and the conversion to axis-angle may grow that tenfold, not more
    np.testing.assert_allclose(bodies["fp32"].poses, bodies["exact"].poses, atol=1e-4)
    assert not np.array_equal(bodies["fp32"].poses, bodies["exact"].poses)  # another path ran


def test_mmar_reconstruct_needs_inputs(records, tmp_path, capsys):
    from mmar.reconstruct import cli

    assert cli([str(tmp_path), "--model", records["none"], "--out", str(tmp_path / "o")]) == 2
    assert "no .npz/.csv/.bvh files" in capsys.readouterr().err


def test_the_readme_example_runs(records, tmp_path, monkeypatch):
    from mmar.data.recording import save_recording_csv

    readme = (REPO / "README.md").read_text().split("## Use a trained model", 1)[1]
    example = readme.split("```python\n", 1)[1].split("```", 1)[0]
    poses, trans = _body()
    save_recording_csv(
        tmp_path / "take.csv", recording_from_body(poses, trans, 60.0, Skeleton.smplh_male())
    )
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(example.replace("results/runs/<id>.json", records["none"]), scope)
    assert (tmp_path / "take_body.npz").is_file()
    streamed = [p for p in scope["final"]] + [scope["pose"]]
    assert all(p.positions.shape == (22, 3) for p in streamed)


@pytest.mark.parametrize("ablation", ["no_sac", "no_tmt", "spatial", "two_scales", "continuous_ae"])
def test_every_ablation_reconstructs_and_streams(tmp_path, ablation):
    """With the whole past and future in its window the stream is the whole-recording pass."""
    cfg = compose("train", [*TINY, f"ablation={ablation}", *job_overrides(tmp_path)])
    model = mmar.load(run(cfg)["path"])
    poses = _poses(model)
    whole = model.reconstruct(poses)
    assert np.isfinite(whole.positions).all()
    frames = _streamed(model, poses, lookahead=len(poses), context=len(poses))[1]
    for t, pose in frames.items():
        np.testing.assert_allclose(pose.rotations, whole.rotations[t], atol=TOLERANCE)
