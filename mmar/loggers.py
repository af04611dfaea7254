"""A job's loggers: CSV folders per stage, one W&B run for the job (offline unless the
user sets WANDB_MODE), and the job's label and log folder."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from mmar.paths import cache_dir as default_cache_dir


class Loggers:
    """Per-stage loggers of one job: CSV folders per stage, one W&B run for the job."""

    def __init__(self, cfg: DictConfig, output_dir: Path):
        self.cfg, self.output_dir, self.wandb_run = cfg, output_dir, None

    def __call__(self, stage: str) -> list:
        from hydra.utils import instantiate

        loggers = []
        for name, spec in (self.cfg.get("logger") or {}).items():
            if name == "wandb":
                loggers.append(instantiate(spec, experiment=self.wandb(), prefix=stage))
            else:
                loggers.append(instantiate(spec, save_dir=str(self.output_dir), name=stage))
        return loggers

    def wandb(self):
        """The job's W&B run, created on first use; offline unless the user set WANDB_MODE."""
        if self.wandb_run is None:
            import os

            import wandb

            os.environ.setdefault("WANDB_MODE", "offline")
            spec = self.cfg.logger.wandb
            self.wandb_run = wandb.init(
                project=spec.get("project", "mmar"), group=spec.get("group"), dir=str(self.output_dir),
                name=run_label(self.cfg), config=OmegaConf.to_container(self.cfg, resolve=True),
                reinit="finish_previous",
            )  # fmt: skip
        return self.wandb_run

    def final(self, record: dict) -> None:
        """The test metrics as a W&B summary and table, then close the run."""
        if self.wandb_run is None and "wandb" in (self.cfg.get("logger") or {}):
            self.wandb()
        if self.wandb_run is not None:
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


def run_label(cfg: DictConfig) -> str:
    meta = cfg.meta
    return "-".join(
        str(x) for x in (cfg.data.name, meta.model, meta.ablation, f"seed{cfg.seed}") if x
    )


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
