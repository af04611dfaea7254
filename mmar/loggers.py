"""A job's loggers: CSV folders per stage, one W&B run for the job (offline unless the
user sets WANDB_MODE), and the job's label and log folder."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import WandbLogger
from omegaconf import DictConfig, OmegaConf

from mmar.paths import cache_dir as default_cache_dir

# what a shared W&B config must not carry: one machine's folders
MACHINE = ("paths", "hydra")


class StageWandbLogger(WandbLogger):
    """One stage's view of the job's W&B run: metrics as ``<stage>/<name>`` on the stage's own
    step axis ``<stage>/step`` (every stage restarts at step 0), hyper-parameters under
    ``<stage>`` in the run's config (a later stage never overwrites an earlier one's)."""

    def __init__(self, stage: str, **options):
        super().__init__(**options)
        self.stage = stage
        self.experiment.define_metric(f"{stage}/step")
        self.experiment.define_metric(f"{stage}/*", step_metric=f"{stage}/step")

    def log_hyperparams(self, params: Mapping[str, Any] | Any) -> None:
        params = dict(params) if isinstance(params, Mapping) else vars(params)
        self.experiment.config.update({self.stage: params}, allow_val_change=True)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        named = {f"{self.stage}/{k}": v for k, v in metrics.items()}
        if step is not None:
            named[f"{self.stage}/step"] = step
        self.experiment.log(named)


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

    def stage_done(self, stage: str, parameters: int, trained_in: str | None) -> None:
        """A stage's parameter count, and for a cached stage where it was trained (its curves are
        in that job's run)."""
        run = self.run()
        if run is not None:
            run.summary[f"{stage}/parameters"] = parameters
            if trained_in:
                run.summary[f"{stage}/trained_in"] = trained_in

    def run(self):
        """The job's W&B run when ``logger`` asks for one (created here, so a job whose stages
        are all cached still gets one), else None."""
        return self.wandb() if "wandb" in (self.cfg.get("logger") or {}) else None

    def run_reference(self) -> str | None:
        """Where this job's W&B run is (a cached stage's entry keeps it)."""
        run = self.wandb_run
        return None if run is None else f"{run.dir} ({run.project}/{run.id})"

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
        return cache_root(cfg) / "outputs" / run_label(cfg)


def cache_root(cfg: DictConfig) -> Path:
    """``paths.cache_dir``, else the default cache (:func:`mmar.paths.cache_dir`)."""
    if cfg.paths.cache_dir:
        return Path(cfg.paths.cache_dir).expanduser().resolve()
    return default_cache_dir()
