"""Cluster sweeps through Hydra's submitit launcher (``hydra/launcher=slurm|local``), run here
on its local executor: every job in its own process, at once, requeued when preempted."""

from __future__ import annotations

import pytest
import torch

from tests.conftest import TINY
from tests.distributed.helpers import job, records, run, sweep

pytestmark = pytest.mark.slow
PREEMPT = "tests.distributed.probe.Preempt"


def test_a_sweep_submits_one_job_each_and_trains_shared_stages_once(tmp_path):
    run(sweep(tmp_path, "ablation=none,no_mrn"), tmp_path / "sweep.log")
    found = records(tmp_path / "results")
    assert sorted(r["meta"]["ablation"] for r in found) == ["no_mrn", "none"]
    assert all(r["status"] == "ok" for r in found)
    for stage in ("tokenizer", "generator"):  # the jobs ran at once: one waited on the other
        assert [r["stages"][stage]["cached"] for r in found].count(False) == 1, stage
        assert len({r["stages"][stage]["key"] for r in found}) == 1
    assert (tmp_path / "multirun" / ".submitit").is_dir()  # submitted, not run in this process


def test_a_preempted_job_is_requeued_and_resumes_exactly(tmp_path):
    """The job signals itself (submitit's preemption signal) at the end of the tokenizer's step 2,
    after the callback that checkpoints on it has looked for a signal: it checkpoints
    after the next step, submitit requeues it, and the rerun resumes from that checkpoint to
    the weights a job never preempted trains."""
    marker = tmp_path / "preempted"
    preempt = [f"+callbacks.preempt._target_={PREEMPT}", "+callbacks.preempt.step=2",
               f"+callbacks.preempt.marker={marker}", "tokenizer.fit.batch_size=8"]  # fmt: skip
    run(sweep(tmp_path / "a", *preempt), tmp_path / "a.log")
    assert marker.exists()
    (record,) = records(tmp_path / "a" / "results")  # the requeued job's; no "interrupted" one
    assert record["status"] == "ok"
    resumed = record["stages"]["tokenizer"]["resumed"]
    assert resumed["checkpoint"] == "preempted-epoch=0-step=3.ckpt" and resumed["step"] == 3
    # the same job (the marker exists now: no signal), never preempted
    run(job(tmp_path / "b", tmp_path / "b" / "cache", *preempt, stages=TINY), tmp_path / "b.log")
    (plain,) = records(tmp_path / "b" / "results")
    assert plain["stages"]["tokenizer"]["resumed"] is None
    assert plain["stages"]["tokenizer"]["key"] == record["stages"]["tokenizer"]["key"]
    weights = [torch.load(r["stages"]["tokenizer"]["path"] + "/model.pt", weights_only=True)
               for r in (record, plain)]  # fmt: skip
    for name, tensor in weights[0]["state_dict"].items():
        assert torch.equal(tensor, weights[1]["state_dict"][name]), name
    assert record["metrics"] == plain["metrics"]


def test_the_slurm_launcher_takes_its_resources_as_overrides():
    """What `-m hydra/launcher=slurm` submits with (no SLURM here: the composed launcher)."""
    from hydra import compose, initialize_config_dir

    import mmar.config  # noqa: F401  (the structured configs conf/ uses)
    from mmar.paths import CONF_DIR

    overrides = ["hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                 "hydra.launcher.gpus_per_node=4", "hydra.launcher.timeout_min=600",
                 "hydra.launcher.mem_gb=200", "trainer=ddp", "trainer.devices=4"]  # fmt: skip
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides, return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.partition, launcher.gpus_per_node, launcher.tasks_per_node) == ("gpu", 4, 4)
    assert (launcher.timeout_min, launcher.mem_gb, launcher.max_num_timeout) == (600, 200, 20)
    assert cfg.trainer.devices == launcher.tasks_per_node  # one process per GPU
