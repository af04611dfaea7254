"""Hydra configuration: the resolvers and structured configs ``conf/`` uses, and composing it
outside ``train.py``."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from mmar.families import register
from mmar.paths import CONF_DIR

# `${len:${data.tracked_joints}}`: model sizes that follow the data (3 or 4 trackers).
OmegaConf.register_new_resolver("len", lambda value: len(value), replace=True)
# `${per256:1.0e-4,${generator.fit.batch_size}}`: a learning rate given per 256 windows of the
# global batch, as the release scales MAN's (its `tblr`); the global batch is fit.batch_size
# on any number of processes (docs/contributing.md, "GPUs and clusters" in the README).
OmegaConf.register_new_resolver(
    "per256", lambda lr, batch: float(lr) * int(batch) / 256, replace=True
)
register()  # the families' section dataclasses: conf/model/<family>.yaml builds on them


def compose(config_name: str = "train", overrides: list[str] | None = None) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with command-line style overrides (no Hydra job)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if not CONF_DIR.is_dir():
        raise FileNotFoundError(
            f"{CONF_DIR}: configuration folder missing; install mmar editable (-e)"
        )
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=list(overrides or []))
