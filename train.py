"""Train and evaluate MotionMAR (or an ablation) for one configuration; Hydra multirun for sweeps.

python train.py                                   # the embedded quickstart, CPU, minutes
python train.py -m ablation=no_sac,no_mrn         # one job per ablation; shared stages reused
python train.py experiment=paper_s1 data.amass_root=/data/AMASS data.split_dir=/data/protocols
"""

from __future__ import annotations

import logging
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

import mmar.config  # noqa: F401  (registers the resolvers and structured configs conf/ uses)
from mmar.loggers import Loggers, output_dir
from mmar.pipeline import ConfigError, run
from mmar.report import print_record
from mmar.results import failure_record

log = logging.getLogger("mmar")


@hydra.main(config_path="conf", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    loggers = Loggers(cfg, output_dir(cfg))
    try:
        record = run(cfg, loggers)
    except ConfigError as error:  # found before any work: nothing ran, so no record
        loggers.close(exit_code=1)
        log.error("config error: %s", error)
        if HydraConfig.get().mode != RunMode.MULTIRUN:
            sys.exit(2)
        return None
    except Exception as error:
        record = failure_record(cfg, error)
        loggers.close(exit_code=1)
        log.exception("job failed; record: %s", record["path"])
        if HydraConfig.get().mode != RunMode.MULTIRUN:
            raise  # a single run fails loudly; in a sweep the other jobs go on
        return None
    print_record(record)
    return record["metrics"].get("mpjpe")


if __name__ == "__main__":
    main()
