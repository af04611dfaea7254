"""Shared fixtures: the protocol skeleton, the shared reference data, temporary caches."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch

from mmar.body import Skeleton

REPO = Path(__file__).resolve().parents[1]


def _find_shared() -> Path | None:
    """../shared (reference values, split lists, CMU clips): tests and CI data, never committed."""
    candidates = [os.environ.get("MMAR_SHARED_DIR"), REPO.parent / "shared", "/work/shared"]
    for candidate in candidates:
        if candidate and (Path(candidate) / "reference").is_dir():
            return Path(candidate)
    return None


SHARED = _find_shared()


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if SHARED is None:
        pytest.skip("../shared (reference data) not found; set MMAR_SHARED_DIR")
    return SHARED


@pytest.fixture(scope="session")
def reference_dir(shared_dir: Path) -> Path:
    return shared_dir / "reference"


@pytest.fixture(scope="session")
def cmu_dir(shared_dir: Path) -> Path:
    """The shared CMU BVH clips (../shared/mocap/cmu)."""
    folder = shared_dir / "mocap" / "cmu"
    if not folder.is_dir():
        pytest.skip(f"{folder} (CMU BVH clips) not found")
    return folder


@pytest.fixture(scope="session")
def skeleton() -> Skeleton:
    return Skeleton.smplh_male()


@pytest.fixture(autouse=True)
def _deterministic(tmp_path, monkeypatch):
    """Every test: fixed seeds, a private cache and W&B offline, nothing written into the repo."""
    torch.manual_seed(0)
    monkeypatch.setenv("MMAR_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb"))


# torch.compile's CPU backend (inductor) builds C++: where no compiler is installed, fit.compile
# cannot run and its tests are skipped.
needs_cxx = pytest.mark.skipif(
    shutil.which(os.environ.get("CXX", "g++")) is None,
    reason="torch.compile's CPU backend needs a C++ compiler",
)

# The TMT tokenizer's model section at test size (width 32, one layer each way, 16 codes of 8).
TINY_TOKENIZER = dict(width=32, heads=2, enc_layers=1, dec_layers=1, code_dim=8, codebook_size=16)

# Seconds-scale pipeline runs for tests of plumbing (not quality): experiment=smoke shrunk further.
TINY_STAGES = [
    "experiment=smoke",
    "prepare.workers=1",
    "tokenizer.fit.epochs=1",
    "tokenizer.fit.windows_per_sequence=8",
    "generator.fit.epochs=1",
    "generator.fit.windows_per_sequence=8",
    "refiner.fit.epochs=1",
]
TINY = [
    *TINY_STAGES,
    "data.synthetic.subjects=3",
    "data.synthetic.takes_per_subject=3",
    "data.synthetic.seconds=[2.0,3.0]",
]


def job_overrides(tmp_path: Path) -> list[str]:
    """Cache, records and logs of a test's pipeline runs, all under its tmp folder."""
    return [
        f"paths.cache_dir={tmp_path / 'cache'}",
        f"paths.results_dir={tmp_path / 'results'}",
        f"paths.output_dir={tmp_path / 'out'}",
    ]
