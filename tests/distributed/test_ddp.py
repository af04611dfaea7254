"""Lightning DDP on CPU (gloo, 2 processes): every MotionMAR stage trains on two ranks as on one.

Each rank takes its consecutive share of every global batch (``fit.batch_size``), weighted so
that the averaged gradient is the global batch's (mmar.distributed.rank_share); validation
metrics sync across ranks; the quantiser's statistics and dead-code restarts are the global
batch's. With the learning rates at 0 the weights change only by those restarts, so the steps of
a 2-process run and a 1-process run on the same data can be compared one by one.
"""

from __future__ import annotations

import json

import pytest
import torch

from mmar.eval.metrics import DEFINITIONS
from tests.distributed.helpers import finish, job, probe, records, run, start, wait_for

pytestmark = pytest.mark.slow
STAGES = ("TokenizerStage", "GeneratorStage", "RefinerStage")
FROZEN = ["tokenizer.optim.lr=0", "generator.optim.lr=0", "refiner.optim.lr=0"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same tiny pipeline on 2 processes and on 1, each in its own cache."""
    tmp = tmp_path_factory.mktemp("ddp")
    for name, trainer in (("two", "trainer=ddp_cpu"), ("one", "trainer=cpu")):
        command = job(
            tmp / name, tmp / name / "cache", trainer, *FROZEN, *probe(tmp / name / "probe")
        )
        run(command, tmp / f"{name}.log")
    return tmp


def load(folder, stage: str, rank: int) -> dict:
    return torch.load(folder / "probe" / f"{stage}-rank{rank}.pt", weights_only=True)


@pytest.mark.parametrize("stage", STAGES)
def test_ranks_share_each_batch_and_end_identical(runs, stage):
    rank0, rank1 = load(runs / "two", stage, 0), load(runs / "two", stage, 1)
    one = load(runs / "one", stage, 0)
    assert rank0["world"] == rank1["world"] == 2 and one["world"] == 1
    # consecutive shares of the same global batches (a batch of 1: rank 1 gets a weight-0 copy)
    for size, a, b in zip(one["sizes"], rank0["sizes"], rank1["sizes"], strict=True):
        assert (a, b) == ((size + 1) // 2, size // 2) or (size == 1 and (a, b) == (1, 1))
    for name, tensor in rank0["state"].items():
        assert torch.equal(tensor, rank1["state"][name]), f"{stage}: {name} differs between ranks"


@pytest.mark.parametrize("stage", STAGES)
def test_two_processes_take_the_steps_of_one(runs, stage):
    rank0, rank1 = load(runs / "two", stage, 0), load(runs / "two", stage, 1)
    one = load(runs / "one", stage, 0)
    assert len(rank0["grads"]) == len(one["grads"]) > 1
    for step, (a, b, g) in enumerate(
        zip(rank0["grads"], rank1["grads"], one["grads"], strict=True)
    ):
        assert torch.equal(a, b), f"{stage} step {step}: the ranks' gradients are not all-reduced"
        # float32 sums in another order: far below the 1e-4 of the gradient's norm allowed here
        assert (a - g).norm() <= 1e-4 * g.norm(), f"{stage} step {step}: not one process's gradient"
    for name, tensor in rank0["state"].items():
        torch.testing.assert_close(tensor, one["state"][name], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("stage", STAGES)
def test_validation_metrics_are_synced(runs, stage):
    rank0, rank1 = load(runs / "two", stage, 0), load(runs / "two", stage, 1)
    one = load(runs / "one", stage, 0)
    assert rank0["val"] and len(rank0["val"]) == len(one["val"])
    for a, b, single in zip(rank0["val"], rank1["val"], one["val"], strict=True):
        assert a == b  # every rank logs the value over all ranks' sequences
        assert a.keys() == single.keys() and "val/mpjpe" in a
        # The published metrics are exact (each rank scored only its share of the 3 sequences;
        # the one its sampler repeats counts once); losses and accuracies are means of the ranks'.
        for key in [k for k in single if k.split("/")[-1] in DEFINITIONS]:
            assert a[key] == pytest.approx(single[key], rel=1e-5, abs=1e-7), key


def test_dead_codes_restart_alike_on_every_rank(runs):
    rank0, rank1 = (load(runs / "two", "TokenizerStage", r) for r in (0, 1))
    one = load(runs / "one", "TokenizerStage", 0)
    assert rank0["restarted"] > 0 and rank0["restarted"] == rank1["restarted"] == one["restarted"]
    codebook = "quantizer.codebook.weight"
    assert torch.equal(rank0["state"][codebook], rank1["state"][codebook])
    torch.testing.assert_close(rank0["state"][codebook], one["state"][codebook])


def test_only_rank_zero_writes(runs):
    (record,) = records(runs / "two" / "results")  # one record, not one per rank
    assert record["status"] == "ok"
    for stage in ("tokenizer", "generator", "refiner"):
        entry = runs / "two" / "cache" / "stages" / stage
        (folder,) = [p for p in entry.iterdir() if p.is_dir()]
        assert json.loads((folder / "info.json").read_text())["processes"] == 2
        history = [json.loads(line) for line in (folder / "history.jsonl").read_text().splitlines()]
        steps = [(line.get("step"), tuple(sorted(line))) for line in history]
        assert len(steps) == len(set(steps)), f"{stage}: a metric logged by two ranks"
    assert not list((runs / "two" / "cache" / "jobs").iterdir())  # the rendezvous is cleared


def test_a_second_job_waits_on_the_stage_lock_and_reuses_it(tmp_path):
    """A 2-process job holds the tokenizer's lock (the probe holds it there); a 1-process job
    with the same stages waits on it, then reuses what the first trained."""
    cache, gate = tmp_path / "cache", tmp_path / "probe"
    shared = [*probe(gate, hold=True)]
    first = start(job(tmp_path / "a", cache, "trainer=ddp_cpu", *shared), tmp_path / "a.log")
    wait_for(lambda: (gate / "held").exists(), "the first job to hold the tokenizer")
    second = start(job(tmp_path / "b", cache, "trainer=cpu", *shared), tmp_path / "b.log")
    wait_for(lambda: "is being made by another job; waiting" in (tmp_path / "b.log").read_text(),
             "the second job to wait on the lock")  # fmt: skip
    (gate / "go").touch()
    finish(first, tmp_path / "a.log")
    finish(second, tmp_path / "b.log")
    (a,), (b,) = records(tmp_path / "a" / "results"), records(tmp_path / "b" / "results")
    assert not a["stages"]["tokenizer"]["cached"] and b["stages"]["tokenizer"]["cached"]
    for stage in ("tokenizer", "generator", "refiner"):  # each trained by one of them, once
        assert [a["stages"][stage]["cached"], b["stages"][stage]["cached"]].count(False) == 1
        assert a["stages"][stage]["key"] == b["stages"][stage]["key"]
