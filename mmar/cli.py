"""The ``mmar`` command: one subcommand per task, each in the module that owns it.

Subcommands are imported lazily so ``mmar --help`` stays instant. Each entry points at a function
taking the remaining argument list (Hydra-style ``key=value`` overrides or its own flags).
"""

from __future__ import annotations

import importlib
import os
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "prepare": ("mmar.data.prepare", "Prepare a protocol's processed store (Hydra overrides)"),
    "import-bvh": ("mmar.data.bvh", "Import BVH mocap as AMASS-format npz on the SMPL skeleton"),
    "visualize": (
        "mmar.viz",
        "Draw an AMASS-format motion, or --compare it with ground truth (png/gif/mp4)",
    ),
    "evaluate": ("mmar.evaluate", "Score a predictor on a test split; write a record"),
    "reconstruct": (
        "mmar.reconstruct",
        "Reconstruct bodies from tracker recordings (trained model)",
    ),
    "tables": ("mmar.tables", "Rebuild the paper's tables from results/runs/ (markdown + LaTeX)"),
    "bench": ("mmar.bench", "Run a benchmark and write JSON into results/bench/"),
    "import-official": (
        "mmar.official",
        "Import the release's published S1/S2/S3 weights as stages",
    ),
}
# The commands that run models in batches keep freed memory for reuse (mmar.allocator), as
# training does: otherwise glibc page-faults every window's large caches in afresh (the bf16
# fast path at batch 64: 17.9 thousand faults a window against none; 1.06x, the median of seven
# process pairs, docs/speed.md).
RETAINS_MEMORY = ("evaluate", "reconstruct", "bench")


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: mmar <command> [args...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"mmar: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    if name in RETAINS_MEMORY:
        from mmar.allocator import retain_freed_memory

        retain_freed_memory()
    module = importlib.import_module(COMMANDS[name][0])
    try:
        return int(module.cli(rest) or 0)
    except Exception as error:
        if not _is_config_error(error) or os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        cause = f"\n{error.__cause__}" if error.__cause__ else ""
        print(f"mmar {name}: config error: {error}{cause}", file=sys.stderr)
        return 2


def _is_config_error(error: Exception) -> bool:
    """A config that does not compose (Hydra's errors) or that ours refuse before any work."""
    from hydra.errors import HydraException

    from mmar.pipeline import ConfigError

    return isinstance(error, HydraException | ConfigError)


if __name__ == "__main__":
    sys.exit(main())
