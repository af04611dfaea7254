"""Hydra configuration: composing ``conf/`` outside of ``train.py`` (CLI commands, tests)."""

from __future__ import annotations

from omegaconf import DictConfig

from mmar.paths import CONF_DIR


def compose(config_name: str = "train", overrides: list[str] | None = None) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with command-line style overrides."""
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
