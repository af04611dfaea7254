"""Train and evaluate MotionMAR (or an ablation) for one configuration; Hydra multirun for sweeps.

python train.py                                   # the embedded quickstart, CPU, minutes
python train.py -m ablation=no_sac,no_mrn         # one job per ablation; shared stages reused
python train.py experiment=paper_s1 data.amass_root=/data/AMASS data.split_dir=/data/protocols
"""

from __future__ import annotations

import logging
import os
import signal
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from lightning.fabric.utilities.rank_zero import rank_zero_only
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig

import mmar.config  # noqa: F401  (registers the resolvers and structured configs conf/ uses)
from mmar.loggers import Loggers, output_dir
from mmar.pipeline import ConfigError, run
from mmar.report import print_record
from mmar.results import failure_record

log = logging.getLogger("mmar")


STOPPED: dict[str, str] = {}  # the signal that stopped the job, for its record
STARTED: list[bool] = []  # a job began: Hydra composed a config


def _interrupt(signum, frame) -> None:
    STOPPED["by"] = signal.Signals(signum).name
    raise KeyboardInterrupt(STOPPED["by"])


@hydra.main(config_path="conf", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    STARTED.append(True)
    loggers = Loggers(cfg, output_dir(cfg))
    for stop in (signal.SIGTERM, signal.SIGINT):  # a scheduler's stop is handled as Ctrl-C
        # unless a cluster launcher handles it (submitit: it requeues on its own signal)
        if signal.getsignal(stop) in (signal.SIG_DFL, signal.default_int_handler):
            signal.signal(stop, _interrupt)
    if rank_zero_only.rank != 0:  # another process of a DDP job: rank 0 records and reports
        run(cfg, loggers)
        return None
    try:
        record = run(cfg, loggers)
    except (KeyboardInterrupt, SIGTERMException, SystemExit) as error:
        # Lightning ends a fit our handler interrupted with exit(1): an interruption too. Any
        # other exit goes on as it is: a cluster launcher requeueing the job (submitit, on its
        # preemption signal: mmar.preemption) exits with its own code and the rerun records.
        if isinstance(error, SystemExit) and not STOPPED:
            raise
        reason = f"stopped by {STOPPED.get('by', type(error).__name__)}"
        record = failure_record(cfg, KeyboardInterrupt(reason), status="interrupted")
        loggers.close(exit_code=1)
        log.error(
            "interrupted (rerun to resume from the stage's checkpoint); record: %s", record["path"]
        )
        sys.exit(130)
    except ConfigError as error:  # found before any work: nothing ran, so no record
        loggers.close(exit_code=1)
        log.error("config error: %s", error)
        if HydraConfig.get().mode != RunMode.MULTIRUN:
            sys.exit(2)
        return None
    except Exception as error:
        record = failure_record(cfg, error)
        loggers.close(exit_code=1)
        # one line; the traceback is in the record (and printed with HYDRA_FULL_ERROR=1)
        log.error("job failed: %s: %s; record: %s", type(error).__name__, error, record["path"])
        if HydraConfig.get().mode != RunMode.MULTIRUN:  # in a sweep the other jobs go on
            if os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            sys.exit(1)
        return None
    print_record(record)
    return record["metrics"].get("mpjpe")


def cli() -> None:
    """Hydra reports a config that does not compose (a typo'd key, an unknown option) with exit 1,
    like any failure; it is a config error, found before any work: exit 2, as ours are."""
    try:
        main()
    except SystemExit as stop:
        if stop.code == 1 and not STARTED:
            sys.exit(2)
        raise


if __name__ == "__main__":
    cli()
