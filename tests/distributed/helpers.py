"""Running ``train.py`` in its own processes, as a user would (Lightning's launcher reruns the
command line for every further rank, which a test process cannot host)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import REPO, TINY

PROBE = "tests.distributed.probe.RankProbe"
# Every stage for a few steps, validated every epoch on 3 held-out sequences, each global batch
# of 23 (and the epoch's last, of 17) split 12/11 (9/8) over 2 ranks; the refiner's batch of 1 leaves
# rank 1 a weight-0 share. No dropout of any kind (drop path, condition dropout: they draw per
# sample, so per rank), so the ranks draw what one process draws.
STAGES = [
    *TINY,
    "data.val_fraction=0.34",
    "tokenizer.fit.batch_size=23", "tokenizer.fit.val_every=1", "tokenizer.model.restart_after=1",
    "generator.fit.batch_size=23", "generator.fit.val_every=1", "generator.fit.val_sequences=null",
    "generator.model.cond_dropout=0", "generator.model.drop_path=0", "refiner.fit.val_every=1",
    "refiner.model.dropout=0",
]  # fmt: skip


def job(tmp: Path, cache: Path, *overrides: str, stages: list[str] = STAGES) -> list[str]:
    """The command line of a job with its cache, records and output folder under ``tmp``."""
    return [
        sys.executable, str(REPO / "train.py"), *stages, f"paths.cache_dir={cache}",
        f"paths.results_dir={tmp / 'results'}", f"hydra.run.dir={tmp / 'out'}", *overrides,
    ]  # fmt: skip


def sweep(tmp: Path, *overrides: str) -> list[str]:
    """A multirun through Hydra's submitit launcher on this machine (conf/hydra/launcher/local)."""
    return [
        sys.executable, str(REPO / "train.py"), "-m", "hydra/launcher=local", *TINY,
        f"paths.cache_dir={tmp / 'cache'}", f"paths.results_dir={tmp / 'results'}",
        f"hydra.sweep.dir={tmp / 'multirun'}", *overrides,
    ]  # fmt: skip


def probe(out: Path, hold: bool = False) -> list[str]:
    return [f"+callbacks.probe._target_={PROBE}", f"+callbacks.probe.out={out}",
            f"+callbacks.probe.hold={hold}"]  # fmt: skip


def start(command: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "1"}
    return subprocess.Popen(
        command, cwd=REPO, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT
    )


def finish(process: subprocess.Popen, log: Path, timeout: float = 300) -> None:
    code = process.wait(timeout)
    assert code == 0, f"{process.args}: exit {code}\n{log.read_text()[-4000:]}"


def run(command: list[str], log: Path) -> None:
    finish(start(command, log), log)


def records(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((folder / "runs").glob("*.json"))]


def wait_for(condition, what: str, timeout: float = 120) -> None:
    """Poll ``condition`` until it holds (a condition, not a time, is what a test waits for)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(0.1)
