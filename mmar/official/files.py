"""Reading the release's published files safely: ``weights_only`` loads, containers unwrapped,
and the evidence that they are the setting the user named.

The archive's layout (``outputs/S1`` for S1): ``vqvae/best.pth.tar`` (a plain state dict),
``var/best.pth.tar`` (the training container; weights in ``['trainer']['var_wo_ddp']``, the
schedule in ``['trainer']['config']['patch_nums']``, the training command in ``['args']``) and
``refiner/best.pth.tar`` (a plain state dict, or ``{'state_dict': ...}``). The refiner's training
container ``refiner/checkpoint.pth.tar`` is not published; when present, the decoding settings it
was trained with are read from it.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from mmar.official.convert import OfficialWeightsError

FILES = {"tokenizer": "vqvae/best.pth.tar", "generator": "var/best.pth.tar",
         "refiner": "refiner/best.pth.tar"}  # fmt: skip
REFINER_CONTAINER = "refiner/checkpoint.pth.tar"


@dataclass(frozen=True)
class Setting:
    """What a published setting is: its trackers, test decoding and published VQ-VAE sizes."""

    name: str
    tracked_joints: tuple[int, ...]
    tau: float  # the release's soft-decoding temperature for this setting
    published: tuple[int, int, int]  # codebook size, code dim, encoder layers


SETTINGS = {
    "s1": Setting("s1", (15, 20, 21), 2.75, (1024, 64, 4)),
    "s2": Setting("s2", (0, 15, 20, 21), 1.0, (1024, 64, 4)),
    "s3": Setting("s3", (15, 20, 21), 1.0, (2048, 256, 6)),
}
SETTING_IN_PATH = re.compile(r"(?:^|[/\\])S([123])(?:[/\\]|$)")


@dataclass
class ReleaseFiles:
    folder: Path
    paths: dict[str, Path]  # stage -> file
    states: dict[str, Mapping[str, Tensor]]  # stage -> the network's state dict
    scales: tuple[int, ...]
    args: dict[str, Any]  # the VAR training command's settings (plain values)
    epoch: int | None
    vae_copy: Mapping[str, Tensor] | None  # the VAR container's own copy of the VQ-VAE
    refiner_inference: dict[str, Any] | None = field(default=None)


def setting_folder(folder: Path, setting: str) -> Path:
    """``outputs/S1`` itself, or the ``S1`` folder inside ``outputs``."""
    inner = folder / setting.upper()
    if inner.is_dir():
        return inner
    others = sorted(p.name for p in folder.glob("S[123]") if p.is_dir())
    if others and not (folder / FILES["tokenizer"]).exists():
        raise OfficialWeightsError(
            f"{folder}: no {setting.upper()} folder (it holds {', '.join(others)}); point at the "
            f"folder that holds {setting.upper()}/, or at {setting.upper()}/ itself"
        )
    return folder


def load(path: Path) -> Any:
    if not path.is_file():
        raise OfficialWeightsError(f"{path}: file not found (the release's archive has it)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, ValueError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise OfficialWeightsError(
            f"{path}: not a readable checkpoint (truncated or damaged?): {reason}"
        ) from None


def _state(obj: Any, path: Path, where: str) -> Mapping[str, Tensor]:
    if not isinstance(obj, Mapping) or not obj or not all(isinstance(k, str) for k in obj):
        raise OfficialWeightsError(f"{path}: {where} is not a state dict ({type(obj).__name__})")
    return obj


def _item(obj: Any, keys: tuple[str, ...], path: Path) -> Any:
    for depth, key in enumerate(keys):
        if not isinstance(obj, Mapping) or key not in obj:
            where = "".join(f"[{k!r}]" for k in keys[:depth]) or "the file"
            raise OfficialWeightsError(f"{path}: {where} has no key {key!r}")
        obj = obj[key]
    return obj


def _plain(value: Any) -> Any:
    if isinstance(value, Tensor):
        return value.item() if value.numel() == 1 else value.tolist()
    return list(value) if isinstance(value, tuple) else value


def read_release(folder: str | Path, setting: str) -> ReleaseFiles:
    """The three files of ``setting`` under ``folder``, unwrapped; errors name file and key."""
    if setting not in SETTINGS:
        raise OfficialWeightsError(f"--setting must be one of {list(SETTINGS)}, got {setting!r}")
    root = setting_folder(Path(folder).expanduser(), setting)
    paths = {stage: root / name for stage, name in FILES.items()}
    raw = {stage: load(path) for stage, path in paths.items()}
    var = paths["generator"]
    refiner = raw["refiner"]
    if isinstance(refiner, Mapping) and "state_dict" in refiner:
        refiner = refiner["state_dict"]
    patch_nums = _item(raw["generator"], ("trainer", "config", "patch_nums"), var)
    args = raw["generator"].get("args") or {}
    release = ReleaseFiles(
        folder=root, paths=paths,
        states={
            "tokenizer": _state(raw["tokenizer"], paths["tokenizer"], "the file"),
            "generator": _state(_item(raw["generator"], ("trainer", "var_wo_ddp"), var), var,
                                "['trainer']['var_wo_ddp']"),
            "refiner": _state(refiner, paths["refiner"], "the file"),
        },
        scales=tuple(int(t) for t in patch_nums),
        args={str(k): _plain(v) for k, v in dict(args).items()},
        epoch=raw["generator"].get("epoch"),
        vae_copy=raw["generator"]["trainer"].get("vae_local"),
    )  # fmt: skip
    container = root / REFINER_CONTAINER
    if container.is_file():
        inference = load(container).get("inference")
        release.refiner_inference = dict(inference) if isinstance(inference, Mapping) else None
    return release


def check_setting(release: ReleaseFiles, setting: str, tracker_joints: int, sizes: tuple) -> None:
    """Refuse files that show another setting: tracker count, paths in the args, published sizes."""
    wanted = SETTINGS[setting]
    var = release.paths["generator"]
    if tracker_joints != len(wanted.tracked_joints):
        raise OfficialWeightsError(
            f"{var}: the weights take {tracker_joints} trackers; {setting.upper()} has "
            f"{len(wanted.tracked_joints)} (S2 adds the pelvis): these are not {setting.upper()} weights"
        )
    for key in ("local_out_dir_path", "vae_ckpt"):
        match = SETTING_IN_PATH.search(str(release.args.get(key, "")))
        if match and f"s{match.group(1)}" != setting:
            raise OfficialWeightsError(
                f"{var}: args[{key!r}] = {release.args[key]!r}: trained as S{match.group(1)}, "
                f"imported as {setting.upper()}"
            )
    others = [s for s, spec in SETTINGS.items() if spec.published == sizes]
    if others and setting not in others:
        raise OfficialWeightsError(
            f"{release.paths['tokenizer']}: codebook {sizes[0]} x {sizes[1]} with {sizes[2]} "
            f"layers are the published {'/'.join(s.upper() for s in others)} sizes, not "
            f"{setting.upper()}'s"
        )
