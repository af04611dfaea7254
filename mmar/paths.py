"""Where mmar keeps what it computes: one absolute cache shared by every job (docs/contributing.md)."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = REPO_ROOT / "conf"
RESULTS_DIR = REPO_ROOT / "results"


def cache_dir() -> Path:
    """``$MMAR_CACHE_DIR``, else ``$XDG_CACHE_HOME/mmar``, else ``~/.cache/mmar``.

    Prepared stores and trained stages live here, never in Hydra's per-job output folder, so every job
    of a sweep finds what the others built.
    """
    if os.environ.get("MMAR_CACHE_DIR"):
        return Path(os.environ["MMAR_CACHE_DIR"]).expanduser().resolve()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return (Path(base) / "mmar").resolve()
