"""``mmar.load``: a trained model as a :class:`~mmar.reconstructor.Reconstructor`, from what a user has.

- a run record (``results/runs/<id>.json``): its resolved config and its stages' folders;
- a stage folder (``<cache>/stages/<stage>/<key>/``, the one the predictor ends with: the refiner,
  or the generator of a ``no_mrn`` run): its upstream stages are found through ``spec.json``, and the
  config is composed from ``overrides`` (the data they were trained on: ``data=amass_s2`` for a
  pelvis-tracking model; a network that does not match it is refused);
- ``official:s1`` (``s2``, ``s3``): the release's weights imported with ``mmar import-official``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from mmar.reconstructor import Reconstructor
from mmar.stage_cache import StageEntry

OFFICIAL = "official:"


def load(
    source: str | Path, overrides: Sequence[str] = (), device: str | torch.device = "cpu"
) -> Reconstructor:
    """The model ``source`` names (see the module doc), on ``device``."""
    text = str(source)
    if text.startswith(OFFICIAL):
        cfg, entries = _official(text[len(OFFICIAL) :], overrides)
    elif Path(text).is_file():
        cfg, entries = _record(Path(text))
    elif (Path(text) / "spec.json").is_file():
        cfg, entries = _stage_folder(Path(text), overrides)
    else:
        raise FileNotFoundError(
            f"{source}: not a run record (.json), a stage folder (with spec.json) or "
            f"official:s1|s2|s3"
        )
    return _reconstructor(cfg, entries, text, torch.device(device))


def _record(path: Path) -> tuple[DictConfig, dict[str, StageEntry]]:
    try:
        record = json.loads(path.read_text())
        config, stages = record["config"], record["stages"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a run record with a config and stages ({error})") from None
    if record.get("status", "ok") != "ok":
        raise ValueError(f"{path}: a {record['status']} run has no trained model")
    entries = {name: _entry(name, Path(stage["path"])) for name, stage in stages.items()}
    return OmegaConf.create(config), entries


def _entry(name: str, folder: Path) -> StageEntry:
    entry = StageEntry(name, folder.name, folder)
    if not entry.done:
        raise FileNotFoundError(f"{entry.model_file}: stage {name!r} has no trained network")
    return entry


def _stage_folder(folder: Path, overrides: Sequence[str]) -> tuple[DictConfig, dict]:
    """The folder's stage and, through each ``spec.json``'s upstream keys, the stages below it."""
    from mmar.config import compose
    from mmar.families import families

    entries, todo = {}, [(folder.parent.name, folder)]
    while todo:
        name, path = todo.pop()
        entries[name] = _entry(name, path)
        spec = json.loads((path / "spec.json").read_text())
        stages = path.parent.parent  # <cache>/stages
        todo += [
            (up, stages / up / key) for up, key in spec["upstream"].items() if up not in entries
        ]
    family = next((f for f in families().values() if set(entries) <= set(f.stages)), None)
    if family is None:
        raise ValueError(f"{folder}: stages {sorted(entries)} are no family's")
    cfg = compose("train", [f"model={family.name}", *overrides])
    return cfg, entries


def _official(setting: str, overrides: Sequence[str]) -> tuple[DictConfig, dict]:
    from mmar.config import compose
    from mmar.loggers import cache_root
    from mmar.official import official_entries

    cfg = compose("train", [f"experiment=paper_{setting}", "weights=official", *overrides])
    return cfg, official_entries(cfg, cache_root(cfg))


def _reconstructor(cfg: DictConfig, entries: dict, source: str, device) -> Reconstructor:
    from mmar.data.prepare import skeleton_for
    from mmar.families import get_family

    networks = {name: entry.load() for name, entry in entries.items()}
    family = get_family(cfg.family)
    missing = [s for s in family.predictor_stages if s not in networks]
    if missing:
        raise ValueError(f"{source}: the {cfg.family} predictor needs the stages {missing}")
    predictor, refiner = family.predictor(networks, cfg)
    tracked = tuple(int(j) for j in cfg.data.tracked_joints)
    reads = _tracker_count(predictor)
    if reads is not None and reads != len(tracked):
        raise ValueError(
            f"{source}: the network reads {reads} trackers, the config's data "
            f"({cfg.data.name}) tracks joints {list(tracked)}; pass the data it was trained on"
        )
    return Reconstructor(
        predictor, refiner, tracked, skeleton_for(cfg.data), window=int(cfg.data.window),
        fps=float(cfg.data.fps), tracker_dim=int(cfg.data.tracker_dim), model=source, device=device,
        offsets=_fixed_offsets(cfg.data),
    )  # fmt: skip


def _fixed_offsets(data: DictConfig) -> dict | None:
    """A device model's given offsets (``data.calibration.offsets: fixed``). Offsets fitted on a
    training split are not kept with the model: such recordings are taken as joint poses."""
    calibration = data.get("calibration")
    if not calibration or calibration.get("offsets") != "fixed":
        return None
    from mmar.data.calibration import CalibrationConfig

    return CalibrationConfig(**OmegaConf.to_container(calibration, resolve=True)).fixed_offsets()


def _tracker_count(predictor) -> int | None:
    """How many trackers the predictor's networks were built for (MAN's SAC, SAGE's decoder)."""
    man = getattr(predictor, "man", None)
    count = (
        man.config.tracker_joints if man is not None else getattr(predictor, "tracker_joints", None)
    )
    return count if isinstance(count, int) else None
