"""A job's loggers: CSV folders per stage, one W&B run for the job (offline unless the
user sets WANDB_MODE), each stage's history in its cache entry, and the job's label and log folder."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import Logger, WandbLogger
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from mmar.paths import cache_dir as default_cache_dir
from mmar.utils import safe_stem

# what a shared W&B config must not carry: one machine's folders
MACHINE = ("paths", "hydra")


class StageWandbLogger(WandbLogger):
    """One stage's view of the job's W&B run: metrics as ``<stage>/<name>`` on the stage's own
    step axis ``<stage>/step`` (every stage restarts at step 0), hyper-parameters under
    ``<stage>`` in the run's config (a later stage never overwrites an earlier one's)."""

    def __init__(self, stage: str, **options):
        super().__init__(**options)
        self.stage = stage
        stage_axis(self.experiment, stage)

    def log_hyperparams(self, params: Mapping[str, Any] | Any) -> None:
        params = dict(params) if isinstance(params, Mapping) else vars(params)
        self.experiment.config.update({self.stage: params}, allow_val_change=True)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        log_stage(self.experiment, self.stage, metrics, step)


def stage_axis(run, stage: str) -> None:
    """``<stage>/*`` plotted against ``<stage>/step``: every stage's curves start at step 0."""
    run.define_metric(f"{stage}/step")
    run.define_metric(f"{stage}/*", step_metric=f"{stage}/step")


def log_stage(run, stage: str, metrics: Mapping[str, float], step: int | None) -> None:
    named = {f"{stage}/{k}": v for k, v in metrics.items()}
    if step is not None:
        named[f"{stage}/step"] = step
    run.log(named)


class StageHistory(Logger):
    """Every metric a stage logs, appended as JSON lines to ``history.jsonl`` in its cache entry.

    A later job that finds the stage cached re-logs these curves into its own W&B run
    (:meth:`Loggers.stage_done`). Lines are only appended, so a resumed stage continues the file;
    :func:`read_history` keeps the last value per step and drops a line torn by a kill.
    """

    def __init__(self, path: Path):
        super().__init__()
        self.path = Path(path)

    @property
    def name(self) -> str:
        return "history"

    @property
    def version(self) -> int:
        return 0

    @rank_zero_only
    def log_hyperparams(self, params: Any, *args: Any, **kwargs: Any) -> None:
        pass  # the stage's config is in the job's config and in the entry's key

    @rank_zero_only
    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        line = {"step": step, "metrics": {k: float(v) for k, v in metrics.items()}}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as file:
            file.write(json.dumps(line, allow_nan=True) + "\n")


def read_history(path: Path) -> Iterator[tuple[int | None, dict[str, float]]]:
    """``(step, metrics)`` in step order from a :class:`StageHistory` file; none if it is absent."""
    if not path.is_file():
        return
    by_step: dict[int | None, dict[str, float]] = {}
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
            step, metrics = entry["step"], dict(entry["metrics"])
        except (ValueError, KeyError, TypeError):
            continue  # the last line of a killed job
        by_step.setdefault(step, {}).update(metrics)
    yield from sorted(by_step.items(), key=lambda item: -1 if item[0] is None else item[0])


class Loggers:
    """Per-stage loggers of one job: CSV folders per stage, one W&B run for the job."""

    def __init__(self, cfg: DictConfig, output_dir: Path):
        self.cfg, self.output_dir, self.wandb_run = cfg, output_dir, None

    def __call__(self, stage: str) -> list:
        from hydra.utils import instantiate

        loggers = []
        for name, spec in (self.cfg.get("logger") or {}).items():
            if name == "wandb":
                loggers.append(StageWandbLogger(stage, experiment=self.wandb()))
            else:
                loggers.append(instantiate(spec, save_dir=str(self.output_dir), name=stage))
        return loggers

    def wandb(self):
        """The job's W&B run, created on first use; offline unless the user set WANDB_MODE."""
        if self.wandb_run is None:
            import os

            import wandb

            os.environ.setdefault("WANDB_MODE", "offline")
            spec, meta = self.cfg.logger.wandb, self.cfg.meta
            config = OmegaConf.to_container(self.cfg, resolve=True)
            tags = [str(self.cfg.data.name), str(meta.model), str(meta.ablation), str(meta.recipe)]
            self.wandb_run = wandb.init(
                project=spec.get("project", "mmar"), group=spec.get("group") or sweep_group(),
                job_type=meta.experiment or None, tags=tags, dir=str(self.output_dir),
                name=run_label(self.cfg, experiment=True), reinit="finish_previous",
                config={k: v for k, v in config.items() if k not in MACHINE},
            )  # fmt: skip
        return self.wandb_run

    def stage_done(
        self, stage: str, parameters: int, trained_in: str | None, history: Path | None = None
    ) -> None:
        """A stage's parameter count; for a cached stage where it was trained, and its training
        curves re-logged from the entry's ``history`` on the stage's own step axis."""
        run = self.run()
        if run is None:
            return
        run.summary[f"{stage}/parameters"] = parameters
        if trained_in:
            run.summary[f"{stage}/trained_in"] = trained_in
        if history is not None:
            stage_axis(run, stage)
            for step, metrics in read_history(history):
                log_stage(run, stage, {k: v for k, v in metrics.items() if math.isfinite(v)}, step)

    def run(self):
        """The job's W&B run when ``logger`` asks for one (created here, so a job whose stages
        are all cached still gets one), else None."""
        return self.wandb() if "wandb" in (self.cfg.get("logger") or {}) else None

    def run_reference(self) -> str | None:
        """Where this job's W&B run is (a cached stage's entry keeps it)."""
        run = self.wandb_run
        return None if run is None else f"{run.dir} ({run.project}/{run.id})"

    def image(self, key: str, path: Path, caption: str) -> None:
        """A picture into the job's W&B run (when it has one)."""
        if self.run() is not None:
            import wandb

            self.wandb_run.log({key: wandb.Image(str(path), caption=caption)})

    def final(self, record: dict) -> None:
        """The test metrics as a W&B summary and table, then close the run."""
        if self.run() is not None:
            import wandb

            self.wandb_run.summary.update({f"test/{k}": v for k, v in record["metrics"].items()})
            rows = record.get("per_sequence") or []
            if rows:
                columns = list(rows[0])
                table = wandb.Table(columns=columns, data=[[r[c] for c in columns] for r in rows])
                self.wandb_run.log({"test/per_sequence": table})
            self.close(0 if record.get("status") == "ok" else 1)

    def close(self, exit_code: int = 0) -> None:
        if self.wandb_run is not None:
            self.wandb_run.finish(exit_code=exit_code)
            self.wandb_run = None


def run_label(cfg: DictConfig, experiment: bool = False) -> str:
    """``<data>-<model>-<ablation>-seed<n>`` (records); with ``experiment`` the experiment too
    (W&B names, where smoke, quickstart and paper runs must differ)."""
    meta = cfg.meta
    parts = (cfg.data.name, meta.experiment if experiment else None, meta.model, meta.ablation)
    return "-".join(str(x) for x in (*parts, f"seed{cfg.seed}") if x)


def sweep_group() -> str | None:
    """A plain ``-m`` sweep's group: its Hydra sweep folder's name (None outside a multirun)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized() or HydraConfig.get().mode != RunMode.MULTIRUN:
        return None
    return Path(HydraConfig.get().sweep.dir).name


def output_dir(cfg: DictConfig) -> Path:
    """The job's log folder: Hydra's per-job output folder, or ``paths.output_dir`` when set."""
    try:
        return Path(cfg.paths.output_dir)
    except Exception:  # composed outside a Hydra job: the hydra: resolver has nothing to read
        return cache_root(cfg) / "outputs" / safe_stem(run_label(cfg))


def cache_root(cfg: DictConfig) -> Path:
    """``paths.cache_dir``, else the default cache (:func:`mmar.paths.cache_dir`)."""
    if cfg.paths.cache_dir:
        return Path(cfg.paths.cache_dir).expanduser().resolve()
    return default_cache_dir()
