"""A stage killed with SIGKILL at any step and rerun trains exactly what an uninterrupted run trains.

The kill comes from inside the training process (a callback that sends SIGKILL to its own process
at a chosen global step of a chosen stage), so the point is exact and the test is deterministic.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO, TINY, job_overrides

# Several steps per epoch and several epochs, checkpoints after every step: kills land mid-epoch,
# on an epoch's last step and right after a validation.
OVERRIDES = [
    *TINY, "stages=[tokenizer,generator]",
    "tokenizer.fit.epochs=3", "tokenizer.fit.batch_size=8", "tokenizer.fit.checkpoint_every_steps=1",
    "generator.fit.epochs=3", "generator.fit.batch_size=8", "generator.fit.checkpoint_every_steps=1",
    "tokenizer.fit.val_every=1", "generator.fit.val_every=2", "tokenizer.fit.log_every=1", "generator.fit.log_every=1",
]  # fmt: skip

JOB = """
import json, os, signal, sys
import lightning as L
import mmar.pipeline as pipeline
from mmar.config import compose

stage, step = sys.argv[1], int(sys.argv[2])

class Kill(L.Callback):
    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step == step:
            os.kill(os.getpid(), signal.SIGKILL)

make = pipeline.make_trainer
def make_trainer(entry, *args, **kwargs):
    trainer = make(entry, *args, **kwargs)
    if entry.name == stage:
        trainer.callbacks.insert(0, Kill())
    return trainer

pipeline.make_trainer = make_trainer
record = pipeline.run(compose("train", sys.argv[3:]))
print("RECORD " + json.dumps({"metrics": record["metrics"], "stages": record["stages"]}))
"""


def _job(
    tmp: Path, stage: str = "-", step: int = -1, overrides=OVERRIDES
) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    command = [sys.executable, "-c", JOB, stage, str(step), *overrides, *job_overrides(tmp)]
    return subprocess.run(command, cwd=tmp, env=env, capture_output=True, text=True, timeout=600)


def _record(done: subprocess.CompletedProcess) -> dict:
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    line = next(x for x in done.stdout.splitlines() if x.startswith("RECORD "))
    return json.loads(line[len("RECORD ") :])


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> dict:
    return _record(_job(tmp_path_factory.mktemp("whole")))


@pytest.mark.slow
@pytest.mark.parametrize(
    "kills",
    [
        [("tokenizer", 4)],  # mid-epoch
        [("tokenizer", 9), ("generator", 6)],  # both stages; the generator on an epoch's last step
        [("generator", 1), ("generator", 13)],  # before any checkpoint, then after an epoch's end
        [("tokenizer", 6), ("tokenizer", 7), ("generator", 12)],  # around validations
    ],
    ids=["tokenizer-mid-epoch", "both-stages", "generator-twice", "around-validation"],
)
def test_a_killed_run_resumes_to_the_uninterrupted_result(tmp_path, uninterrupted, kills):
    for stage, step in kills:
        killed = _job(tmp_path, stage, step)
        assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    resumed = _record(_job(tmp_path))
    assert resumed["metrics"] == uninterrupted["metrics"]  # every digit, not only the printed ones
    last_kill = dict(kills)  # the record says where its last resume started (also once cached)
    for stage, step in last_kill.items():
        assert 0 < resumed["stages"][stage]["resumed"]["step"] < step, resumed["stages"][stage]


@pytest.mark.slow
def test_the_refiner_resumes_exactly_too(tmp_path):
    """The refiner trains on its own clips (mmar.stages.refiner_data), through the same loader."""
    overrides = [o for o in OVERRIDES if not o.startswith("stages=")]
    overrides += [
        "refiner.fit.epochs=3",
        "refiner.fit.batch_size=2",
        "refiner.fit.checkpoint_every_steps=1",
    ]
    for folder in ("whole", "killed"):
        (tmp_path / folder).mkdir()
    whole = _record(_job(tmp_path / "whole", overrides=overrides))
    assert _job(tmp_path / "killed", "refiner", 5, overrides).returncode == -signal.SIGKILL
    resumed = _record(_job(tmp_path / "killed", overrides=overrides))
    assert resumed["metrics"] == whole["metrics"] and resumed["stages"]["refiner"]["resumed"]


def test_checkpoints_within_epochs_follow_the_fit_cadence(tmp_path):
    from datetime import timedelta

    from mmar.stage_cache import StageEntry
    from mmar.training import MidEpochCheckpoint, checkpoint_callbacks

    entry = StageEntry("tokenizer", "k", tmp_path)
    epoch, steps, minutes = checkpoint_callbacks(
        entry, {"checkpoint_every_steps": 3, "checkpoint_every_minutes": 2.5}
    )
    assert not isinstance(epoch, MidEpochCheckpoint) and epoch._every_n_epochs == 1
    assert steps._every_n_train_steps == 3 and minutes._train_time_interval == timedelta(
        minutes=2.5
    )
    names = {c.CHECKPOINT_NAME_LAST for c in (epoch, steps, minutes)}
    assert names == {"last", "last-steps", "last-time"}  # one link each; the newest one resumes
    assert len(checkpoint_callbacks(entry, {"checkpoint_every_minutes": None})) == 1
