"""Model files: a trained network as ``{"kind", "config", "state_dict"}``, written and read here.

Every stage's product (its cache entry's ``model.pt``) and every imported release network is such a
file: the network's dataclass config as plain values and its CPU state dict. :func:`load_model`
rebuilds the frozen network (eval mode, no gradients) in one read: the kind names the classes, and
the tokenizer's ``hierarchy`` field picks the temporal or the spatial one. Loading leaves the
global random number generator as it was. Every read is ``weights_only`` (:func:`read_weights`):
a file that is empty, truncated, garbage or holds anything but tensors and plain values is a
:class:`ModelFileError` naming it, never unpickled.
"""

from __future__ import annotations

import pickle
import re
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mmar.models.man import MANConfig, MotionAutoregressiveNetwork
from mmar.models.refiner import MotionRefiner, RefinerConfig
from mmar.models.sage.decoder import FullBodyDecoder, FullBodyDecoderConfig
from mmar.models.sage.diffusion import DenoiserConfig, LatentDenoiser
from mmar.models.sage.vqvae import SageTokenizerConfig, SageTokenizers
from mmar.models.spatial import SpatialTokenizer, SpatialTokenizerConfig
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig

# kind -> {variant: (config class, model class)}; the variant is the config's ``hierarchy`` field
KINDS: dict[str, dict[str, tuple[type, type[nn.Module]]]] = {
    "tokenizer": {
        "temporal": (TokenizerConfig, MotionTokenizer),
        "spatial": (SpatialTokenizerConfig, SpatialTokenizer),
    },
    "man": {"temporal": (MANConfig, MotionAutoregressiveNetwork)},
    "refiner": {"temporal": (RefinerConfig, MotionRefiner)},
    "sage_tokenizers": {"temporal": (SageTokenizerConfig, SageTokenizers)},
    "sage_denoiser": {"temporal": (DenoiserConfig, LatentDenoiser)},
    "sage_decoder": {"temporal": (FullBodyDecoderConfig, FullBodyDecoder)},
}


class ModelFileError(ValueError):
    """A model file that cannot be read as the network asked for; the message names the file."""


def model_classes(kind: str, variant: str = "temporal") -> tuple[type, type[nn.Module]]:
    """The config and model classes of ``kind`` (a tokenizer's ``variant`` is its hierarchy)."""
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r}; known: {list(KINDS)}")
    variants = KINDS[kind]
    if variant not in variants:
        raise ValueError(f"{kind}: hierarchy must be one of {list(variants)}, got {variant!r}")
    return variants[variant]


def kind_of(model: nn.Module) -> str:
    for kind, variants in KINDS.items():
        if any(type(model) is cls for _, cls in variants.values()):
            return kind
    raise ValueError(f"{type(model).__name__} is not a network with a model file kind")


def model_payload(model: nn.Module) -> dict[str, Any]:
    """What :func:`save_model` writes: the kind, the dataclass config (tuples as lists) and the
    CPU state dict."""
    config = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(model.config).items()}
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return {"kind": kind_of(model), "config": config, "state_dict": state}


def save_model(model: nn.Module, path: str | Path) -> Path:
    """Write ``model``'s file (the caller makes it atomic: a stage entry renames it into place)."""
    path = Path(path)
    torch.save(model_payload(model), path)
    return path


def build_model(payload: dict[str, Any], source: str = "model file") -> nn.Module:
    """The frozen network of a :func:`model_payload`."""
    kind, config = payload.get("kind"), payload.get("config")
    if kind not in KINDS or not isinstance(config, dict):
        raise ModelFileError(f"{source}: not a model file (kind {kind!r})")
    config_cls, model_cls = model_classes(kind, config.get("hierarchy", "temporal"))
    unknown = set(config) - {f.name for f in fields(config_cls)}
    if unknown:
        raise ModelFileError(f"{source}: unknown {kind} config fields {sorted(unknown)}")
    # Reading a file must not move the global random stream: the stage trained next starts from
    # its seed whatever networks it was handed.
    with torch.random.fork_rng(devices=[]):
        model = model_cls(config_cls(**config))
    model.load_state_dict(payload["state_dict"])
    return model.eval().requires_grad_(False)


def read_weights(path: str | Path) -> Any:
    """What a file saved by ``torch.save`` holds, read ``weights_only`` onto the CPU (a model
    file, a Lightning checkpoint); :class:`ModelFileError` naming the file if it cannot be."""
    try:
        size = Path(path).stat().st_size
    except OSError as err:
        raise ModelFileError(f"{path}: cannot be read ({err.strerror})") from None
    if size == 0:
        raise ModelFileError(f"{path}: empty file (0 bytes)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # torch's message advises unpickling: it is not repeated
        raise ModelFileError(
            f"{path}: not readable as weights ({size} bytes): corrupt, or it holds objects other "
            "than tensors and plain values, which are never unpickled"
        ) from None
    except Exception as err:  # the reader's own errors: truncated zip, EOF, bad records
        first = re.split(r"(?<=\.)\s", str(err).strip(), maxsplit=1)[0]  # its first sentence
        reason = f"{type(err).__name__}: {first}"[:200]
        raise ModelFileError(
            f"{path}: not readable as weights ({size} bytes, truncated or corrupt: {reason})"
        ) from None


def load_model(path: str | Path, kind: str | None = None) -> nn.Module:
    """The frozen network (eval mode, no gradients) of a model file; ``kind`` checks what it is."""
    payload = read_weights(path)
    found = payload.get("kind") if isinstance(payload, dict) else type(payload).__name__
    if kind is not None and found != kind:
        raise ModelFileError(f"{path}: not a {kind} model file (kind {found!r})")
    return build_model(payload, str(path))
