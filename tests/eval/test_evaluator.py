"""The Evaluator on a tiny prepared store: baselines, the Lightning path and ``mmar evaluate``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from mmar.body.rotations import identity_6d, rotmat_to_6d, sixd_to_rotmat
from mmar.data.datamodule import MotionDataModule
from mmar.data.prepare import prepare
from mmar.eval.baselines import GroundTruthPredictor, MeanPosePredictor, build_predictor
from mmar.eval.evaluate import Evaluator
from mmar.eval.metrics import DEFINITIONS, ERROR_METRICS, metric_collection
from mmar.eval.protocol import body_positions
from mmar.evaluate import cli
from mmar.results import load_records
from tests.data.helpers import write_motion

# 120 Hz source frames: the test split holds 11 (shorter than a window), 44 and 64 frames at 60 fps.
SOURCES = {"train": [40, 50, 60, 70], "test": [24, 90, 130]}
POSITIONS = ("mpjpe", "hand_pe", "upper_pe", "lower_pe", "root_pe", "mpjve")
ROTATIONS = ("mpjre", "mpjre_body", "root_re")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw")
    (root / "splits").mkdir()
    for split, lengths in SOURCES.items():
        names = [f"{split}/s{i}_poses.npz" for i in range(len(lengths))]
        for i, (name, frames) in enumerate(zip(names, lengths, strict=True)):
            write_motion(root / name, frames=frames, seed=10 * len(split) + i)
        (root / "splits" / f"{split}.txt").write_text("\n".join(names) + "\n")
    cache = tmp_path_factory.mktemp("cache")
    config = {"name": "toy", "source": "folder", "root": str(root), "tracked_joints": [15, 20, 21]}
    return config, cache


@pytest.fixture(scope="module")
def store(data):
    config, cache = data
    return prepare(config, cache, workers=1, progress=False)


@pytest.fixture(scope="module")
def mean_pose(store):
    return MeanPosePredictor.from_split(store.split("train"))


def test_ground_truth_posed_from_the_head_is_the_stored_world(store):
    test, skeleton = store.split("test"), store.skeleton
    for i in range(len(test)):
        seq = {k: torch.from_numpy(np.array(v)) for k, v in test.sequence(i).items()}
        posed = body_positions(seq["targets"], seq["head"][:, :3, 3], skeleton)
        torch.testing.assert_close(posed, seq["positions"], rtol=0, atol=1e-5)


@pytest.mark.parametrize("protocol", ["online", "offline"])
def test_ground_truth_scores_exactly_zero(store, protocol):
    test = store.split("test")
    exact = Evaluator(GroundTruthPredictor(), protocol=protocol, gt_rotations="targets")
    result = exact.evaluate(test)
    assert {name: result.metrics[name] for name in ERROR_METRICS} == dict.fromkeys(
        ERROR_METRICS, 0.0
    )
    assert result.metrics["jitter"] == result.metrics["gt_jitter"] > 0
    assert list(result.per_sequence["name"]) == test.names
    assert list(result.per_sequence["frames"]) == [11, 44, 64] and result.frames == 119

    raw = Evaluator(GroundTruthPredictor(), protocol=protocol).evaluate(test).metrics
    assert all(raw[name] == 0.0 for name in POSITIONS)
    assert all(raw[name] < 1e-3 for name in ROTATIONS)  # float32 noise against the raw axis-angle


def test_mean_pose_is_the_orthonormalised_training_mean(store, mean_pose):
    targets = np.asarray(store.split("train").fields["targets"], dtype=np.float64)
    expected = rotmat_to_6d(sixd_to_rotmat(torch.from_numpy(targets.mean(axis=0)))).float()
    torch.testing.assert_close(mean_pose.pose, expected)
    rotmats = sixd_to_rotmat(mean_pose.pose)
    torch.testing.assert_close(
        rotmats @ rotmats.mT, torch.eye(3).expand(22, 3, 3), atol=1e-6, rtol=0
    )
    assert mean_pose(torch.zeros(5, 20, 3, 18)).shape == (5, 20, 22, 6)


def test_mean_pose_errors_are_finite_and_clearly_positive(store, mean_pose):
    result = Evaluator(mean_pose).evaluate(store.split("test"))
    assert all(math.isfinite(v) for v in result.metrics.values())
    assert result.metrics["mpjpe"] > 1 and result.metrics["mpjre"] > 1
    assert all(result.metrics[name] > 0.01 for name in ERROR_METRICS)
    # published aggregation: the mean of per-sequence means, not of frames
    for name in DEFINITIONS:
        assert result.metrics[name] == pytest.approx(result.per_sequence[name].mean(), rel=1e-9)


def test_test_step_path_gives_the_evaluate_numbers(store, mean_pose):
    evaluator = Evaluator(mean_pose, skeleton=store.skeleton)
    metrics = metric_collection()
    for batch in MotionDataModule(store).test_dataloader():
        assert batch["targets"].shape[0] == 1
        pred6d = evaluator.predict(batch["trackers"][0])[None]
        evaluator.update(metrics, batch, pred6d)
    lightning = {name: float(value) for name, value in metrics.compute().items()}
    assert lightning == pytest.approx(evaluator.evaluate(store.split("test")).metrics, rel=1e-12)


def test_refiner_output_is_what_gets_scored(store):
    seen = []

    def to_identity(pred):
        seen.append(tuple(pred.shape))
        return identity_6d(*pred.shape[:-1])

    test = store.split("test")
    refined = Evaluator(GroundTruthPredictor(), refiner=to_identity).evaluate(test).metrics
    identity = Evaluator(lambda t: identity_6d(*t.shape[:2], 22)).evaluate(test).metrics
    assert seen == [(1, 11, 22, 6), (1, 44, 22, 6), (1, 64, 22, 6)]
    assert refined == identity and refined["mpjpe"] > 1
    with pytest.raises(ValueError, match="the refiner returned"):
        Evaluator(GroundTruthPredictor(), refiner=lambda p: p[:, 1:]).evaluate(test)


def test_modules_are_evaluated_in_eval_mode_and_restored(store):
    class Recorder(nn.Module):
        def __init__(self):
            super().__init__()
            self.modes = set()

        def forward(self, trackers):
            self.modes.add(self.training)
            return identity_6d(*trackers.shape[:2], 22)

    recorder = Recorder().train()
    Evaluator(recorder, protocol="offline").evaluate(store.split("test"), max_sequences=2)
    assert recorder.modes == {False} and recorder.training


def test_bad_settings_are_named(store, mean_pose):
    with pytest.raises(ValueError, match="unknown protocol 'causal'"):
        Evaluator(mean_pose, protocol="causal")
    with pytest.raises(ValueError, match="gt_rotations"):
        Evaluator(mean_pose, gt_rotations="wrapped")
    with pytest.raises(ValueError, match="no skeleton"):
        Evaluator(mean_pose).update(metric_collection(), {}, None)
    shifted = store.skeleton
    shifted = type(shifted)(shifted.rest_joints * 1.1, source="tall")
    with pytest.raises(ValueError, match="not the one"):
        Evaluator(mean_pose, skeleton=shifted).evaluate(store.split("test"))
    with pytest.raises(ValueError, match="unknown predictor 'oracle'"):
        build_predictor("oracle", store)


def _cli_args(data, out, *flags):
    config, cache = data
    overrides = [
        "data.source=folder", f"+data.root={config['root']}", "data.name=toy",
        f"paths.cache_dir={cache}", "prepare.workers=1",
    ]  # fmt: skip
    return [*overrides, *flags, "--out", str(out), "--no-progress"]


def _strict(text):
    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_cli_writes_a_record(data, store, tmp_path, capsys):
    flags = ("--predictor", "ground_truth", "--protocol", "offline", "--gt-rotations", "targets")
    assert cli(_cli_args(data, tmp_path, *flags)) == 0
    (record,) = load_records(tmp_path)
    assert _strict((tmp_path / f"{record['id']}.json").read_text()) == record
    assert (record["kind"], record["predictor"], record["protocol"]) == (
        "evaluate", "ground_truth", "offline",
    )  # fmt: skip
    assert record["data"]["counts"] == {"train": 4, "test": 3}
    assert record["data"]["store"] == str(store.path)
    assert all(record["metrics"][name] == 0 for name in ERROR_METRICS)
    assert [row["name"] for row in record["per_sequence"]] == store.split("test").names
    assert set(record["versions"]) == {"python", "torch", "mmar"} and "git_commit" in record
    assert "record:" in capsys.readouterr().out


def test_cli_rejects_an_unknown_predictor(data, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli(_cli_args(data, tmp_path, "--predictor", "oracle"))
    assert exit_info.value.code == 2
    assert "invalid choice: 'oracle'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
