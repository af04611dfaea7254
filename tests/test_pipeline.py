"""The whole pipeline: the quickstart at test sizes, stage reuse across a sweep, resuming a killed
run, and the records it writes."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mmar.config import compose
from mmar.data.prepare import prepare
from mmar.eval.baselines import MeanPosePredictor
from mmar.eval.evaluate import Evaluator
from mmar.pipeline import run
from mmar.results import load_records
from tests.conftest import REPO, TINY, TINY_STAGES, job_overrides, needs_cxx


def records(tmp_path: Path) -> list[dict]:
    return load_records(tmp_path / "results" / "runs")


@pytest.mark.slow
def test_quickstart_at_test_sizes_beats_the_mean_pose(tmp_path):
    cfg = compose("train", ["experiment=smoke", *job_overrides(tmp_path)])
    record = run(cfg)
    assert record["status"] == "ok" and record["data"]["synthetic"]
    assert all(math.isfinite(v) for v in record["metrics"].values())
    assert [r["id"] for r in records(tmp_path)] == [record["id"]]
    store = prepare(cfg.data, cfg.paths.cache_dir, 1, progress=False)
    mean_pose = MeanPosePredictor.from_split(store.split("train"))
    baseline = Evaluator(mean_pose).evaluate(store.split("test")).metrics
    for metric in ("mpjpe", "mpjre", "hand_pe", "upper_pe", "lower_pe"):
        assert record["metrics"][metric] < baseline[metric], metric
    assert record["metrics"]["mpjpe"] < 0.75 * baseline["mpjpe"]
    assert set(record["stages"]) == {"tokenizer", "generator", "refiner"}
    assert record["parameters"]["counted"] == (
        record["parameters"]["generator"] + record["parameters"]["refiner"]
    )


def test_no_mrn_scores_the_decoded_motion(tmp_path):
    record = run(compose("train", [*TINY, "ablation=no_mrn", *job_overrides(tmp_path)]))
    assert set(record["stages"]) == {"tokenizer", "generator"}
    assert record["meta"]["ablation"] == "no_mrn" and math.isfinite(record["metrics"]["mpjpe"])


def _train(tmp_path: Path, *overrides: str, **popen) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    command = [sys.executable, str(REPO / "train.py"), *overrides]
    command += [o for o in job_overrides(tmp_path) if not o.startswith("paths.output_dir")]
    return subprocess.Popen(command, cwd=tmp_path, env=env, text=True, **popen)


@pytest.mark.slow
def test_a_sweep_trains_the_shared_tokenizer_once_and_survives_a_failing_job(tmp_path):
    """4 jobs: heads=3 does not divide the width, so those two fail; the others share a tokenizer."""
    sweep = _train(
        tmp_path, "-m", *TINY, "ablation=none,no_sac", "generator.model.heads=2,3",
        f"hydra.sweep.dir={tmp_path / 'multirun'}", stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    output, _ = sweep.communicate(timeout=600)
    assert sweep.returncode == 0, output
    done = sorted(records(tmp_path), key=lambda r: (r["meta"]["ablation"], r["status"] == "ok"))
    assert [(r["meta"]["ablation"], r["status"]) for r in done] == [
        ("no_sac", "failed"), ("no_sac", "ok"), ("none", "failed"), ("none", "ok"),
    ]  # fmt: skip
    assert all("divisible" in r["error"] for r in done if r["status"] == "failed")
    no_sac, none = (r for r in done if r["status"] == "ok")
    assert no_sac["stages"]["tokenizer"]["key"] == none["stages"]["tokenizer"]["key"]
    # none ran first (Hydra's job order) and trained it; no_sac reused it
    assert not none["stages"]["tokenizer"]["cached"] and no_sac["stages"]["tokenizer"]["cached"]
    assert no_sac["stages"]["generator"]["key"] != none["stages"]["generator"]["key"]
    assert not no_sac["stages"]["generator"]["cached"]
    trained = list((tmp_path / "cache" / "stages" / "tokenizer").iterdir())
    assert len(trained) == 1


@pytest.mark.slow
def test_a_killed_run_resumes_from_its_checkpoint(tmp_path):
    overrides = [*TINY, "tokenizer.fit.epochs=60", "stages=[tokenizer,generator]"]
    job = _train(
        tmp_path,
        *overrides,
        "hydra.run.dir=out1",
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    stages = tmp_path / "cache" / "stages" / "tokenizer"
    deadline = time.monotonic() + 300
    while not list(stages.glob("*/checkpoints/last.ckpt")) and time.monotonic() < deadline:
        time.sleep(0.2)
    job.send_signal(signal.SIGKILL)
    job.wait()
    (entry,) = stages.iterdir()
    assert (entry / "checkpoints" / "last.ckpt").is_file() and not (entry / "model.pt").exists()

    again = _train(
        tmp_path, *overrides, "hydra.run.dir=out2", stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    output, _ = again.communicate(timeout=600)
    assert again.returncode == 0, output
    log = (tmp_path / "out2" / "train.log").read_text()
    assert "resuming from epoch=" in log  # the file last.ckpt linked to, with its epoch and step
    with open(tmp_path / "out2" / "tokenizer" / "version_0" / "metrics.csv") as rows:
        epochs = [int(row["epoch"]) for row in csv.DictReader(rows) if row["epoch"]]
    assert min(epochs) > 0, "the rerun started again from the first epoch"
    (record,) = records(tmp_path)
    assert record["status"] == "ok" and not record["stages"]["tokenizer"]["cached"]
    assert (entry / "model.pt").is_file()


@pytest.mark.slow
def test_sigterm_writes_an_interrupted_record_and_exits_non_zero(tmp_path):
    job = _train(tmp_path, *TINY, "tokenizer.fit.epochs=200", "hydra.run.dir=out",
                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
    stages = tmp_path / "cache" / "stages" / "tokenizer"
    deadline = time.monotonic() + 300
    while not list(stages.glob("*/checkpoints/last.ckpt")) and time.monotonic() < deadline:
        time.sleep(0.2)
    job.send_signal(signal.SIGTERM)
    output, _ = job.communicate(timeout=120)
    assert job.returncode == 130, output
    (record,) = records(tmp_path)
    assert record["status"] == "interrupted" and "SIGTERM" in record["error"], record["error"]


def test_records_are_strict_json_with_what_tables_need(tmp_path):
    record = run(
        compose("train", [*TINY, "stages=[tokenizer,generator]", *job_overrides(tmp_path)])
    )
    saved = json.loads(Path(record["path"]).read_text())
    for key in (
        "id",
        "meta",
        "seed",
        "data",
        "metrics",
        "stages",
        "parameters",
        "timings",
        "config",
        "versions",
        "git_commit",
    ):
        assert key in saved, key
    assert saved["data"]["protocol"] == "synthetic" and saved["config"]["seed"] == 0
    assert len(saved["per_sequence"]) == saved["data"]["counts"]["test"]
    assert saved["data"]["listed"] == saved["data"]["counts"]  # nothing lost in preparation
    assert saved["data"]["failed"] == {"train": 0, "test": 0}


def test_wandb_runs_offline_and_logs_every_stage(tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)  # the default must be offline by itself
    logging = ["tokenizer.fit.log_every=1", "generator.fit.log_every=1"]  # TINY trains a step
    overrides = [*TINY, *logging, "stages=[tokenizer,generator]", "logger=wandb"]
    record = run(compose("train", [*overrides, *job_overrides(tmp_path)]))
    assert record["status"] == "ok" and os.environ["WANDB_MODE"] == "offline"
    (offline,) = (tmp_path / "out" / "wandb").glob("offline-run-*")
    (history,) = offline.glob("*.wandb")
    logged = history.read_bytes()
    for key in ("tokenizer/train/loss", "generator/train/loss", "tokenizer/step", "generator/step",
                "lr-AdamW", "tokenizer/parameters", "test/per_sequence", "test/mpjpe",
                "synthetic-smoke-motionmar-none-seed0", "smoke"):  # fmt: skip
        assert key.encode() in logged, key
    assert b"tokenizer-train/loss" not in logged  # one namespace per stage, not a prefix
    assert str(tmp_path / "cache").encode() not in logged  # no machine paths in the config
    (image,) = offline.glob("files/media/images/test/reconstruction_*.png")
    assert image.stat().st_size > 10_000 and b"test/reconstruction" in logged

    # Again: both stages are cached, and their training curves come back from the entries.
    history = Path(record["stages"]["tokenizer"]["path"]) / "history.jsonl"
    lines = [json.loads(line) for line in history.read_text().splitlines()]
    assert any("train/loss" in line["metrics"] for line in lines)
    elsewhere = f"paths.output_dir={tmp_path / 'again'}"
    again = run(compose("train", [*overrides, *job_overrides(tmp_path), elsewhere]))
    assert again["stages"]["tokenizer"]["cached"] and again["stages"]["generator"]["cached"]
    (replayed,) = (tmp_path / "again" / "wandb").glob("offline-run-*/*.wandb")
    for key in ("tokenizer/train/loss", "generator/train/loss", "tokenizer/trained_in"):
        assert key.encode() in replayed.read_bytes(), key


def test_cmu_clips_end_to_end(tmp_path, cmu_dir):
    record = run(
        compose(
            "train", [*TINY_STAGES, "data=cmu", f"data.bvh_dir={cmu_dir}", *job_overrides(tmp_path)]
        )
    )
    assert (
        record["status"] == "ok"
        and record["data"]["name"] == "cmu"
        and not record["data"]["synthetic"]
    )
    assert record["data"]["counts"] == {"train": 5, "test": 2}
    assert all(math.isfinite(v) for v in record["metrics"].values())


def test_gorp_sim_from_the_cmu_clips_end_to_end(tmp_path, cmu_dir):
    overrides = [
        *TINY_STAGES,
        "data=gorp_sim_cmu",
        f"data.base.bvh_dir={cmu_dir}",
        *job_overrides(tmp_path),
    ]
    cfg = compose("train", overrides)
    assert cfg.tokenizer.model.tracker_dim == cfg.generator.model.tracker_dim == 19
    record = run(cfg)
    assert record["status"] == "ok" and record["data"]["protocol"] == "gorp_sim"
    assert all(math.isfinite(record["metrics"][m]) for m in ("mpjpe", "mpjve"))


def test_the_stage_key_hashes_what_changes_the_weights_and_not_the_cadence(tmp_path):
    """Logging and checkpoint cadence reuse a trained stage; a learning rate does not, nor does
    the validation cadence (each validation draws from the global RNG the training also draws
    from, mmar.stages.config.CADENCE)."""
    first = run(compose("train", [*TINY, "stages=[tokenizer,generator]", *job_overrides(tmp_path)]))
    cadence = [
        "tokenizer.fit.log_every=1",
        "tokenizer.fit.checkpoint_every_steps=3",
        "progress=true",
    ]
    again = run(
        compose(
            "train", [*TINY, "stages=[tokenizer,generator]", *cadence, *job_overrides(tmp_path)]
        )
    )
    assert again["stages"]["tokenizer"]["key"] == first["stages"]["tokenizer"]["key"]
    assert again["stages"]["tokenizer"]["cached"]
    other = run(compose("train", [*TINY, "stages=[tokenizer,generator]", "tokenizer.optim.lr=3e-3",
                                  *job_overrides(tmp_path)]))  # fmt: skip
    assert other["stages"]["tokenizer"]["key"] != first["stages"]["tokenizer"]["key"]
    assert not other["stages"]["tokenizer"]["cached"]
    validated = run(compose("train", [*TINY, "stages=[tokenizer,generator]", "tokenizer.fit.val_every=2",
                                      *job_overrides(tmp_path)]))  # fmt: skip
    assert not validated["stages"]["tokenizer"]["cached"]


def test_a_config_holds_only_its_familys_sections():
    from mmar.pipeline import check_config

    with pytest.raises(ValueError, match=r"sections \['tokenizer'\], which are not sage's"):
        check_config(compose("train", ["model=sage", "+tokenizer.model.width=64"]))
    assert {"tokenizer", "generator", "refiner"}.isdisjoint(compose("train", ["model=sage"]))
    assert not any(k.startswith("sage") for k in compose("train"))


def test_a_job_without_the_predictors_stages_fails_before_training():
    from mmar.pipeline import check_config

    with pytest.raises(ValueError, match=r"needs the stages \['tokenizer', 'generator'\]"):
        check_config(compose("train", ["stages=[tokenizer]"]))


def test_a_config_error_exits_2_and_writes_no_record(tmp_path):
    job = _train(
        tmp_path, "model=sage", "recipe=paper", stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    output, _ = job.communicate(timeout=300)
    assert job.returncode == 2, output
    assert "config error" in output and "which are not sage's" in output
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize(
    "override, says",
    [("tokenizer.loss.velocityy=1", "Key 'velocityy' not in 'TokenizerLoss'"),
     ("data=amass_s4", "Could not find 'data/amass_s4'")],
)  # fmt: skip
def test_a_config_that_does_not_compose_exits_2(tmp_path, override, says):
    """Hydra's own errors are config errors too: its short message, exit 2, no record."""
    for sweep in ([], ["-m"]):
        job = _train(tmp_path, *sweep, override, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        output, _ = job.communicate(timeout=120)
        assert job.returncode == 2 and says in output and "Traceback" not in output, output
    assert not (tmp_path / "results").exists()


def test_a_typo_in_a_stage_section_fails_when_the_config_is_composed():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match=r"tokenizer\.loss\.velocityy"):
        compose("train", ["tokenizer.loss.velocityy=1"])
    with pytest.raises(ConfigCompositionException, match=r"generator\.optim\.lr"):
        compose("train", ["generator.optim.lr=fast"])


def test_the_tokenizer_trains_in_float32_under_a_mixed_precision_trainer():
    """As released: trainer=gpu (16-mixed) runs MAN and MRN in fp16, the VQ-VAE in fp32, and a
    stage's cache key holds the precision it actually trains in."""
    from mmar.pipeline import stage_config

    cpu, gpu = (compose("train", [f"trainer={t}"]) for t in ("cpu", "gpu"))
    assert stage_config("tokenizer", gpu)[2]["precision"] == "32-true"
    assert stage_config("tokenizer", gpu)[2] == stage_config("tokenizer", cpu)[2]
    assert stage_config("generator", gpu)[2]["precision"] == "16-mixed"
    assert stage_config("refiner", gpu)[2]["precision"] == "16-mixed"


def test_an_unset_fused_optimiser_leaves_stage_keys_as_they_were():
    """``optim.fused: null`` (fused under bf16, the loop in float32) is not hashed, so the keys
    of the shipped records' stages stay what they were; a set value is."""
    from mmar.pipeline import stage_config

    default = compose("train", TINY)
    for name in ("tokenizer", "generator", "refiner"):
        assert default[name].optim.fused is None
        assert "fused" not in stage_config(name, default)[2]["stage"]["optim"]
    forced = compose("train", [*TINY, "generator.optim.fused=true"])
    assert stage_config("generator", forced)[2]["stage"]["optim"]["fused"] is True


def test_a_tokenizer_that_drops_hashes_its_dropout_masks():
    """The TMT tokenizer's dropout masks (mmar.models.dropout) are in the key of a tokenizer
    that drops anything; a dropout-free one (every shipped record's) keeps its key."""
    from mmar.models.dropout import MASKS
    from mmar.pipeline import stage_config

    assert compose("train", TINY).tokenizer.model.dropout == 0.0
    assert "revision" not in stage_config("tokenizer", compose("train", TINY))[2]
    dropping = compose("train", [*TINY, "tokenizer.model.dropout=0.1"])
    assert stage_config("tokenizer", dropping)[2]["revision"] == MASKS
    assert "revision" not in stage_config("generator", dropping)[2]  # its upstream key moves


@needs_cxx
def test_a_compiled_stage_trains_under_its_own_key(tmp_path):
    """``fit.compile``: the stage trains and validates compiled, under a key of its own; an eager
    stage's key hashes no ``compile`` (keys from before the option stay valid)."""
    from mmar.pipeline import stage_config

    stages = [*TINY, "stages=[tokenizer,generator]", *job_overrides(tmp_path)]
    eager = compose("train", stages)
    assert "compile" not in stage_config("generator", eager)[2]["fit"]
    from torch._dynamo.utils import counters

    first = run(eager)
    counters.clear()
    compiled = run(compose("train", [*stages, "generator.fit.compile=true"]))
    assert counters["stats"]["unique_graphs"] >= 1  # MAN's forward went through the compiler
    assert compiled["status"] == "ok" and compiled["stages"]["tokenizer"]["cached"]
    assert compiled["stages"]["generator"]["key"] != first["stages"]["generator"]["key"]
    assert not compiled["stages"]["generator"]["cached"]
    assert all(math.isfinite(compiled["metrics"][m]) for m in ("mpjpe", "mpjre"))
    with pytest.raises(Exception, match=r"generator\.fit\.compile"):
        compose("train", ["generator.fit.compile=sometimes"])
    from mmar.pipeline import check_config

    with pytest.raises(ValueError, match=r"tokenizer\.fit\.compile: only MAN's stage"):
        check_config(compose("train", ["tokenizer.fit.compile=true"]))


def test_evaluation_runs_where_the_trainer_runs_unless_told():
    import torch

    from mmar.pipeline import eval_device

    assert eval_device(compose("train")).type == "cpu"
    assert eval_device(compose("train", ["eval.device=cpu", "trainer=gpu"])).type == "cpu"
    gpu = eval_device(compose("train", ["trainer=gpu"]))
    assert gpu.type == ("cuda" if torch.cuda.is_available() else "cpu")
