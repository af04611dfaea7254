"""The release's published weights as ordinary mmar stages: ``mmar import-official``.

``mmar import-official <dir> --setting s1|s2|s3`` reads ``<dir>/S1/{vqvae,var,refiner}/best.pth.tar``
(or ``<dir>/{vqvae,var,refiner}/...``), checks every key and shape against the sizes read off the
tensors (:mod:`mmar.official.convert`), checks that the files are the setting named and belong
together (:mod:`mmar.official.files`), and writes three stage entries,
``<cache>/official/<setting>/{tokenizer,generator,refiner}/model.pt``, in the format every trained
stage has. ``python train.py experiment=paper_s1 weights=official`` then evaluates them with no
training (:func:`official_entries`), after checking that the config describes the same networks.

The imported modules reproduce the release's own outputs to 1e-5 (``tests/official/``
against ``../shared/reference/official``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path

import torch

from mmar.data.protocols import PAPER_SETTINGS
from mmar.official.convert import (
    OfficialWeightsError,
    convert,
    generator_config,
    generator_rules,
    refiner_config,
    refiner_rules,
    tokenizer_config,
    tokenizer_rules,
)
from mmar.official.files import SETTINGS, ReleaseFiles, check_setting, read_release
from mmar.stage_cache import StageEntry

__all__ = ["SETTINGS", "OfficialWeightsError", "import_official", "official_entries"]
STAGES = ("tokenizer", "generator", "refiner")
# Fields that shape training only (dropout, initialisation, codebook upkeep): the weights do not
# show them and evaluation does not use them, so a config may differ there.
TRAINING_ONLY = {
    "dropout", "beta", "restart_after", "usage_decay", "cond_dropout", "adaln_gamma",
    "adaln_scale", "head_scale", "drop_path",
}  # fmt: skip


def official_entry(cache: Path, setting: str, stage: str) -> StageEntry:
    return StageEntry(stage, f"official-{setting}", Path(cache) / "official" / setting / stage)


def convert_release(release: ReleaseFiles, setting: str) -> dict[str, torch.nn.Module]:
    """The three mmar modules of the release's files, every check passed."""
    from mmar.models.motionmar import check_compatible

    states, paths = release.states, release.paths
    heads = int(release.args.get("vqvae_heads", 4))
    window = release.scales[-1]
    tok = tokenizer_config(states["tokenizer"], paths["tokenizer"], release.scales, heads, window)
    man = generator_config(states["generator"], paths["generator"], release.scales, release.args)
    mrn = refiner_config(states["refiner"], paths["refiner"])
    check_setting(release, setting, tok.tracker_joints, (tok.codebook_size, tok.code_dim,
                                                         tok.enc_layers))  # fmt: skip
    try:
        check_compatible(tok, man)
    except ValueError as err:
        raise OfficialWeightsError(
            f"{paths['generator']} and {paths['tokenizer']}: {err}"
        ) from None
    _check_vae_copy(release)
    return {
        "tokenizer": convert(tok, tokenizer_rules(tok), states["tokenizer"], paths["tokenizer"]),
        "generator": convert(man, generator_rules(man), states["generator"], paths["generator"]),
        "refiner": convert(mrn, refiner_rules(mrn), states["refiner"], paths["refiner"]),
    }


def _check_vae_copy(release: ReleaseFiles) -> None:
    """The VAR container keeps the VQ-VAE it was trained on: it must be the one imported."""
    copy, ours = release.vae_copy, release.states["tokenizer"]
    if copy is None:
        return
    differs = [k for k in ours if k not in copy or not torch.equal(copy[k], ours[k])]
    if differs or set(copy) - set(ours):
        key = differs[0] if differs else sorted(set(copy) - set(ours))[0]
        raise OfficialWeightsError(
            f"{release.paths['generator']}: its ['trainer']['vae_local'] (the VQ-VAE it was trained "
            f"on) differs from {release.paths['tokenizer']} at key {key!r}"
        )


def import_official(folder: str | Path, setting: str, cache: str | Path) -> dict[str, StageEntry]:
    """Convert the release's files of ``setting`` and write them as stage entries under ``cache``."""
    from mmar.utils import file_digest

    release = read_release(folder, setting)
    modules = convert_release(release, setting)
    entries = {}
    for stage, module in modules.items():
        entry = official_entry(Path(cache), setting, stage)
        source = release.paths[stage]
        info = {
            "parameters": sum(p.numel() for p in module.parameters()), "seconds": 0.0,
            "source": str(source.resolve()), "sha256": file_digest(source), "setting": setting,
            "release_epoch": release.epoch, "refiner_inference": release.refiner_inference,
        }  # fmt: skip
        entry.save(module, info)
        entries[stage] = entry
    return entries


def official_setting(weights: Mapping, data: Mapping) -> str:
    setting = weights.get("setting") or PAPER_SETTINGS.get(str(data.get("name")))
    if setting not in SETTINGS:
        raise ValueError(
            f"weights=official: no published setting for data {data.get('name')!r}; set "
            f"weights.setting to one of {list(SETTINGS)}"
        )
    return setting


def official_entries(cfg, cache: Path) -> dict[str, StageEntry]:
    """The imported stages the config's ``stages`` name, checked against what the config builds."""
    setting = official_setting(cfg.weights, cfg.data)
    entries = {}
    for stage in cfg.stages:
        if stage not in STAGES:
            raise ValueError(f"weights=official: the release has no {stage!r} stage ({STAGES})")
        entry = official_entry(cache, setting, stage)
        if not entry.done:
            raise ValueError(
                f"weights=official: {entry.model_file} not found; import the release's {setting.upper()} "
                f"weights first: mmar import-official <folder> --setting {setting}"
            )
        _check_config(entry, stage, cfg)
        entries[stage] = entry
    return entries


def _check_config(entry: StageEntry, stage: str, cfg) -> None:
    """The imported network must be the one the config describes (sizes, scales, trackers, ...)."""
    from omegaconf import OmegaConf

    from mmar.models.checkpoint import model_classes

    model = OmegaConf.to_container(cfg[stage].model, resolve=True)
    kind = {"tokenizer": "tokenizer", "generator": "man", "refiner": "refiner"}[stage]
    config_cls = model_classes(kind, model.get("hierarchy", "temporal"))[0]
    expected = json.loads(json.dumps(asdict(config_cls(**model))))  # tuples as lists
    imported = torch.load(entry.model_file, map_location="cpu", weights_only=True, mmap=True)
    differences = [
        f"{stage}.model.{key}={expected.get(key)!r} (imported: {value!r})"
        for key, value in imported["config"].items()
        if key not in TRAINING_ONLY and expected.get(key) != value
    ]
    if differences:
        raise ValueError(
            f"weights=official: the config does not describe the imported {stage} "
            f"({entry.model_file}): {'; '.join(differences)}. The published weights fix the "
            "networks: use experiment=paper_s1|s2|s3 and no ablation that changes a model"
        )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mmar import-official",
        description="Import the release's published S1/S2/S3 weights as mmar stages.",
    )
    parser.add_argument("folder", type=Path, help="the release's outputs/ (or outputs/S1) folder")
    parser.add_argument("--setting", required=True, choices=sorted(SETTINGS))
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="mmar's cache (default: $MMAR_CACHE_DIR or ~/.cache/mmar)")  # fmt: skip
    return parser


def cli(argv: list[str]) -> int:
    from mmar.paths import cache_dir

    args = _parser().parse_args(argv)
    cache = (args.cache_dir or cache_dir()).expanduser().resolve()
    try:
        entries = import_official(args.folder, args.setting, cache)
    except OfficialWeightsError as err:
        print(f"mmar import-official: {err}", file=sys.stderr)
        return 1
    for stage, entry in entries.items():
        info = entry.info
        print(f"{stage:<10} {info['parameters']:>12,} parameters  {entry.model_file}")
    experiment = {"s1": "paper_s1", "s2": "paper_s2", "s3": "paper_s3"}[args.setting]
    cache_override = f" paths.cache_dir={cache}" if args.cache_dir else ""
    print(
        f"evaluate them: python train.py experiment={experiment} weights=official{cache_override}"
    )
    return 0
