"""Preparation under concurrency, repairs, leaks, dying workers and read-only caches.

Two jobs preparing one store take turns and share it; every listed file's state (the failed ones
too) decides whether a store is current; one file under two names, or two files of one content,
in two splits is refused; a worker killed on a file reports that file and the batch goes on; a
complete cache that is read-only is reused; and the manifest says how many sequences each split
listed, kept and lost.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import mmar.data.prepare as prep
from mmar.config import compose
from mmar.data.prepare import prepare, read_amass
from mmar.data.protocols import ProtocolError
from mmar.data.store import StoreError, write_split
from mmar.pipeline import run
from tests.conftest import REPO, TINY, job_overrides
from tests.data.helpers import write_motion

NAMES = {
    "train": [f"A/s{i}/take{i}_poses.npz" for i in range(3)],
    "test": [f"A/t{i}/take{i}_poses.npz" for i in range(3)],
}


def _lists(root: Path, splits: dict[str, list[str]]) -> None:
    (root / "splits").mkdir(exist_ok=True)
    for split, names in splits.items():
        (root / "splits" / f"{split}.txt").write_text("\n".join(names) + "\n")


@pytest.fixture
def folder(tmp_path):
    root = tmp_path / "raw"
    for n, name in enumerate(n for names in NAMES.values() for n in names):
        write_motion(root / name, frames=40 + 5 * n, seed=n)
    _lists(root, NAMES)
    return {"name": "toy", "source": "folder", "root": str(root), "tracked_joints": [15, 20, 21]}


def _prepare(folder, tmp_path, workers: int = 1):
    return prepare(folder, tmp_path / "cache", workers=workers, progress=False)


def _counting(monkeypatch) -> list[str]:
    """The names the next preparations process (in this process: workers=1)."""
    seen, real = [], prep.process
    monkeypatch.setattr(prep, "process", lambda task, *a: seen.append(task.name) or real(task, *a))
    return seen


# --- two jobs, one store ------------------------------------------------------------------------

JOB = """
import json, logging, sys, time
from pathlib import Path
import mmar.data.prepare as prep
from mmar.config import compose

logging.basicConfig(level=logging.INFO, stream=sys.stderr)
ready, cache = Path(sys.argv[1]), sys.argv[2]
seen, real = [], prep.process

def slow(task, *args):  # long enough for the other job to arrive while this one works
    seen.append(task.name)
    time.sleep(0.1)
    return real(task, *args)

prep.process = slow
data = compose("train", sys.argv[3:]).data
ready.touch()
while len(list(ready.parent.glob("*.ready"))) < 2:  # both start together
    time.sleep(0.01)
store = prep.prepare(data, cache, workers=1, progress=False)
print("RESULT " + json.dumps({"path": str(store.path), "processed": len(seen),
                              "counts": store.manifest["counts"]}))
"""


def test_two_jobs_preparing_one_store_take_turns_and_share_it(tmp_path):
    cache = tmp_path / "cache"
    (tmp_path / "sync").mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    jobs = [
        subprocess.Popen(
            [sys.executable, "-c", JOB, str(tmp_path / "sync" / f"{i}.ready"), str(cache), *TINY],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [job.communicate(timeout=300) for job in jobs]
    for job, (_, err) in zip(jobs, outputs, strict=True):
        assert job.returncode == 0, err
    results = [json.loads(out.split("RESULT ", 1)[1]) for out, _ in outputs]
    assert results[0]["path"] == results[1]["path"] and results[0]["counts"] == results[1]["counts"]
    assert sorted(r["processed"] for r in results)[0] == 0  # the second one prepared nothing
    assert sum(r["processed"] > 0 for r in results) == 1
    logs = "".join(err for _, err in outputs)
    assert "waiting" in logs and "is up to date" in logs
    assert len(list((cache / "stores").glob("*/manifest.json"))) == 1
    assert not list((cache / "stores").rglob("*.tmp*")) and not list(cache.rglob("parts"))


def test_two_writers_of_one_split_never_share_a_temporary_file(tmp_path):
    """Unique temporary names (mmar.utils.atomic_write): concurrent writers both finish."""
    rng = np.random.default_rng(0)
    parts = [(f"s{i}", {"aa": rng.normal(size=(50, 3)), "targets": rng.normal(size=(50, 4))}) for i in range(20)]  # fmt: skip
    errors, written = [], []

    def writer():
        try:
            written.append(write_split(tmp_path / "train", iter(parts), total=1000))
        except Exception as err:  # the test reports any
            errors.append(err)

    threads = [threading.Thread(target=writer) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors and len(written) == 4
    content = [{name: (f["size"], f["sha256"]) for name, f in w.items()} for w in written]
    assert all(c == content[0] for c in content)
    assert sorted(p.name for p in (tmp_path / "train").iterdir()) == [
        "aa.npy", "names.json", "offsets.npy", "targets.npy",
    ]  # fmt: skip


# --- freshness covers every listed file -----------------------------------------------------------


def test_a_repaired_file_that_failed_before_is_picked_up(folder, tmp_path, monkeypatch):
    bad = tmp_path / "raw" / NAMES["train"][1]
    good = bad.read_bytes()
    bad.write_bytes(good[:300])
    first = _prepare(folder, tmp_path)
    assert first.manifest["counts"]["train"] == 2
    seen = _counting(monkeypatch)
    assert _prepare(folder, tmp_path).manifest["counts"]["train"] == 2 and seen == []  # a no-op
    bad.write_bytes(good)  # repaired
    repaired = _prepare(folder, tmp_path)
    assert NAMES["train"][1] in seen  # prepared again (the parts are gone: every file is read)
    assert repaired.manifest["counts"]["train"] == 3 and repaired.manifest["failures"] == []
    assert repaired.split("train").names == NAMES["train"]


def test_changed_removed_and_still_broken_files_are_seen(folder, tmp_path, monkeypatch):
    root = tmp_path / "raw"
    broken = root / NAMES["test"][2]
    broken.write_bytes(b"not an npz")
    _prepare(folder, tmp_path)
    seen = _counting(monkeypatch)
    broken.write_bytes(b"still not an npz, longer")  # changed, still broken: tried again
    assert _prepare(folder, tmp_path).manifest["failed"]["test"] == 1 and NAMES["test"][2] in seen
    seen.clear()
    (root / NAMES["train"][0]).unlink()  # removed
    store = _prepare(folder, tmp_path)
    assert store.manifest["counts"]["train"] == 2 and NAMES["train"][0] in seen
    assert (
        "not found"
        in {f["name"]: f["error"] for f in store.manifest["failures"]}[NAMES["train"][0]]
    )
    # failures recorded before they had stats: a file that is there now may be repaired (tried
    # again), one still missing is unchanged
    manifest_path = store.path / "manifest.json"

    def strip_stats() -> None:
        manifest = json.loads(manifest_path.read_text())
        for failure in manifest["failures"]:
            failure.pop("stat")
        manifest_path.write_text(json.dumps(manifest))

    strip_stats()
    seen.clear()
    _prepare(folder, tmp_path)
    assert NAMES["test"][2] in seen
    broken.unlink()
    _prepare(folder, tmp_path)
    strip_stats()  # both failed files are missing now
    seen.clear()
    _prepare(folder, tmp_path)
    assert seen == []


# --- aliases are leakage --------------------------------------------------------------------------


def test_one_file_under_two_names_in_two_splits_is_refused(folder, tmp_path):
    root = tmp_path / "raw"
    dotted = NAMES["train"][0].replace("/", "/./", 1)  # A/./s0/take0_poses.npz
    _lists(root, {"train": NAMES["train"], "test": [*NAMES["test"], dotted]})
    with pytest.raises((StoreError, ProtocolError)) as caught:
        _prepare(folder, tmp_path)
    assert NAMES["train"][0] in str(caught.value) and "train" in str(caught.value)
    link = root / "B" / "link_poses.npz"
    link.parent.mkdir()
    link.symlink_to(root / NAMES["train"][1])
    _lists(root, {"train": NAMES["train"], "test": [*NAMES["test"], "B/link_poses.npz"]})
    with pytest.raises(StoreError, match="same file") as caught:
        _prepare(folder, tmp_path)
    assert f"train entry '{NAMES['train'][1]}' and test entry 'B/link_poses.npz'" in str(
        caught.value
    )


def test_two_files_of_one_content_in_two_splits_are_refused(folder, tmp_path):
    root = tmp_path / "raw"
    (root / "C").mkdir()
    shutil.copy(root / NAMES["train"][2], root / "C" / "copy_poses.npz")
    _lists(root, {"train": NAMES["train"], "test": [*NAMES["test"], "C/copy_poses.npz"]})
    with pytest.raises(StoreError, match="same content") as caught:
        _prepare(folder, tmp_path)
    assert f"train entry '{NAMES['train'][2]}' and test entry 'C/copy_poses.npz'" in str(
        caught.value
    )
    assert not list((tmp_path / "cache").glob("stores/*/manifest.json"))  # no store to train on


# --- a worker killed on a file ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Poisoned:
    """A reader whose worker dies (SIGKILL, as the OOM killer does) on files named ``poison``."""

    key: str = "poisoned"

    def __call__(self, path, data, skeleton, tracked):
        if "poison" in path.name:
            os.kill(os.getpid(), signal.SIGKILL)
        return read_amass(path, data, skeleton, tracked)


def test_a_killed_worker_is_reported_with_its_file_and_the_rest_goes_on(
    folder, tmp_path, monkeypatch
):
    root = tmp_path / "raw"
    write_motion(root / "P" / "poison_poses.npz", frames=44, seed=41)
    train = [*NAMES["train"], "P/poison_poses.npz", "A/x/more_poses.npz"]
    write_motion(root / "A" / "x" / "more_poses.npz", frames=47, seed=42)
    _lists(root, {"train": train, "test": NAMES["test"]})
    real = prep.resolve_source
    monkeypatch.setattr(
        prep, "resolve_source", lambda *a: dataclasses.replace(real(*a), reader=Poisoned())
    )
    store = _prepare(folder, tmp_path, workers=2)
    report = json.loads((store.path / "report.json").read_text())
    (killed,) = report["failures"]
    assert killed["name"] == "P/poison_poses.npz" and killed["error"] == prep.KILLED
    assert killed["file"] == str(root / "P" / "poison_poses.npz")
    assert store.manifest["counts"] == {"train": 4, "test": 3}
    assert store.split("train").names == [n for n in train if "poison" not in n]


# --- a read-only cache ------------------------------------------------------------------------------

REUSE = """
import json, logging, sys
logging.basicConfig(level=logging.INFO)
from mmar.config import compose
from mmar.pipeline import run
record = run(compose("train", sys.argv[1:]))
print("RESULT " + json.dumps({k: v["cached"] for k, v in record["stages"].items()}))
"""


def _without_root_powers() -> list[str]:
    """A command prefix under which permission bits hold (root ignores them otherwise)."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without setpriv: a read-only cache cannot be made")
    return [setpriv, "--bounding-set", "-dac_override,-dac_read_search,-fowner", "--"]


def test_a_complete_read_only_cache_is_reused(tmp_path):
    overrides = [*TINY, "stages=[tokenizer,generator]", *job_overrides(tmp_path)]
    assert run(compose("train", overrides))["status"] == "ok"
    cache = tmp_path / "cache"
    again = f"paths.output_dir={tmp_path / 'again'}"
    command = [*_without_root_powers(), sys.executable, "-c", REUSE, *overrides, again]
    subprocess.run(["chmod", "-R", "a-w", str(cache)], check=True)
    try:
        probe = subprocess.run(
            [*_without_root_powers(), "touch", str(cache / "probe")], capture_output=True
        )
        assert probe.returncode != 0, "the cache is still writable"
        job = subprocess.run(
            command, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
            timeout=300,
        )  # fmt: skip
    finally:
        subprocess.run(["chmod", "-R", "u+w", str(cache)], check=True)
    assert job.returncode == 0, job.stderr[-3000:]
    assert json.loads(job.stdout.split("RESULT ", 1)[1]) == {"tokenizer": True, "generator": True}
    assert "reused without the lock" in job.stderr


# --- listed, kept and failed per split --------------------------------------------------------------


def test_the_manifest_counts_what_each_split_listed_kept_and_lost(folder, tmp_path, caplog):
    root = tmp_path / "raw"
    (root / NAMES["test"][0]).unlink()
    (root / NAMES["test"][1]).write_bytes(b"garbage")
    with caplog.at_level("WARNING", logger="mmar.data.prepare"):
        store = _prepare(folder, tmp_path)
    manifest = store.manifest
    assert manifest["listed"] == {"train": 3, "test": 3}
    assert manifest["counts"] == {"train": 3, "test": 1}
    assert manifest["failed"] == {"train": 0, "test": 2}
    report = json.loads((store.path / "report.json").read_text())
    assert (report["listed"], report["counts"], report["failed"]) == (
        manifest["listed"], manifest["counts"], manifest["failed"],
    )  # fmt: skip
    assert {f["split"] for f in report["failures"]} == {"test"}
    assert "test split: kept 1 of its 3 listed sequences, 2 failed" in caplog.text
