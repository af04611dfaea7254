"""What every stage shares: config sections checked against defaults, the data it is told about,
and the model file format (``{"kind", "config", "state_dict"}``) with its frozen loader."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import nn

from mmar.body import Skeleton

DATA_KEYS = ("tracked_joints", "rest_joints", "fps", "window")
M = TypeVar("M", bound=nn.Module)


def with_defaults(stage: str, section: str, given: Mapping, defaults: Mapping) -> dict:
    """``given`` over ``defaults``; an unknown key is an error (a typo would silently do nothing)."""
    unknown = set(given) - set(defaults)
    if unknown:
        raise ValueError(
            f"{stage}: unknown {section} keys {sorted(unknown)}; known: {list(defaults)}"
        )
    return {**defaults, **given}


def check_data(stage: str, data: Mapping) -> Skeleton:
    """The data description every stage needs; returns the skeleton the store was prepared with."""
    missing = [key for key in DATA_KEYS if key not in data]
    if missing:
        raise ValueError(f"{stage}: data lacks {missing} (needs {list(DATA_KEYS)})")
    return Skeleton(torch.tensor(data["rest_joints"], dtype=torch.float64))


def export_model(kind: str, model: nn.Module) -> dict[str, Any]:
    """A stage's ``model.pt``: the model's dataclass config (plain lists) and its CPU state dict."""
    config = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(model.config).items()}
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return {"kind": kind, "config": config, "state_dict": state}


def load_model(path: str | Path, kind: str, config_cls: type, model_cls: type[M]) -> M:
    """The frozen model (eval mode, no gradients) of a ``model.pt`` of ``kind``."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    found = payload.get("kind") if isinstance(payload, dict) else type(payload).__name__
    if found != kind:
        raise ValueError(f"{path}: not a {kind} model file (kind {found!r})")
    unknown = set(payload["config"]) - {f.name for f in fields(config_cls)}
    if unknown:
        raise ValueError(f"{path}: unknown {kind} config fields {sorted(unknown)}")
    model = model_cls(config_cls(**payload["config"]))
    model.load_state_dict(payload["state_dict"])
    return model.eval().requires_grad_(False)
