"""What the SAGE stages share: model files and their loaders, frozen upstream networks, the
optimiser, the full-body motion loss and the sizes every network takes from the data.

The stages, in training order (``conf/model/sage.yaml``):

1. ``sage_vqvae`` (:mod:`mmar.stages.sage_vqvae`): both part tokenizers, then their latent
   statistics;
2. ``sage_upper`` / ``sage_lower`` (:mod:`mmar.stages.sage_diffusion`): the latent denoisers, the
   lower one conditioned on the ground-truth upper latent;
3. ``sage_decoder`` (:mod:`mmar.stages.sage_decoder`): the full-body decoder on the latents the
   frozen denoisers sample;
4. ``sage_refiner`` (:mod:`mmar.stages.sage_refiner`): the unidirectional GRU on the whole SAGE
   predictor's online output.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import TypeVar

import lightning as L
import torch
from torch import Tensor

from mmar import losses
from mmar.body import Skeleton
from mmar.body.rotations import sixd_to_rotmat
from mmar.models.sage import FullBodyDecoder, FullBodyDecoderConfig, SagePredictor
from mmar.models.sage_diffusion import DenoiserConfig, LatentDenoiser
from mmar.models.sage_vqvae import SageTokenizerConfig, SageTokenizers
from mmar.stages.common import load_model

TOKENIZERS_KIND, DENOISER_KIND, DECODER_KIND = "sage_tokenizers", "sage_denoiser", "sage_decoder"
OPTIM_DEFAULTS = {
    "lr": 2.0e-4, "weight_decay": 1.0e-4, "betas": [0.9, 0.999], "milestones": [], "gamma": 0.1,
}  # fmt: skip
BODY_LOSS_DEFAULTS = {"rec": 1.0, "root_weight": 1.0, "velocity": 1.0, "local_joints": 1.0,
                      "hands": 1.0}  # fmt: skip
C = TypeVar("C")


def model_config(stage: str, cls: type[C], model: Mapping, given: Mapping) -> C:
    """``cls(**given, **model)``; an unknown key, or one contradicting the data, is an error."""
    unknown = set(model) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"{stage}: unknown model ({cls.__name__}) fields {sorted(unknown)}")
    config = cls(**{**given, **model})
    for key, value in given.items():
        if getattr(config, key) != value:
            raise ValueError(
                f"{stage}: model.{key}={getattr(config, key)} but the data gives {value}"
            )
    return config


def data_sizes(data: Mapping) -> dict[str, int]:
    """What every SAGE network takes from the data: the trackers and the window."""
    return {"tracker_joints": len(data["tracked_joints"]), "window": int(data["window"])}


def load_tokenizers(path: str | Path) -> SageTokenizers:
    return load_model(path, TOKENIZERS_KIND, SageTokenizerConfig, SageTokenizers)


def load_denoiser(path: str | Path) -> LatentDenoiser:
    return load_model(path, DENOISER_KIND, DenoiserConfig, LatentDenoiser)


def load_decoder(path: str | Path) -> FullBodyDecoder:
    return load_model(path, DECODER_KIND, FullBodyDecoderConfig, FullBodyDecoder)


def load_sage_predictor(
    upper_path: str | Path,
    lower_path: str | Path,
    decoder_path: str | Path,
    steps: int = 5,
    seed: int | None = None,
    noise: str = "fresh",
) -> SagePredictor:
    """The SAGE predictor of three trained stages' model files (all frozen)."""
    return SagePredictor(
        load_denoiser(upper_path), load_denoiser(lower_path), load_decoder(decoder_path), steps,
        seed, noise,
    )  # fmt: skip


class FrozenUpstream(L.LightningModule):
    """A stage holding trained upstream networks (the submodules named in ``frozen``) fixed.

    They stay in eval mode whatever ``train()`` is told, and stay out of checkpoints: they are
    reloaded from their model files, and put back into a checkpoint being loaded (so resuming and
    ``load_from_checkpoint`` stay strict).
    """

    frozen: tuple[str, ...] = ()

    def train(self, mode: bool = True):
        super().train(mode)
        for name in self.frozen:
            getattr(self, name).eval()
        return self

    def _frozen_prefixes(self) -> tuple[str, ...]:
        return tuple(f"{name}." for name in self.frozen)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint["state_dict"]
        for key in [k for k in state if k.startswith(self._frozen_prefixes())]:
            del state[key]

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        for name in self.frozen:
            checkpoint["state_dict"].update(getattr(self, name).state_dict(prefix=f"{name}."))


def adamw_multistep(parameters, optim: Mapping) -> dict:
    """AdamW, the learning rate multiplied by ``gamma`` at each epoch of ``milestones``."""
    optimizer = torch.optim.AdamW(
        parameters, lr=optim["lr"], weight_decay=optim["weight_decay"], betas=tuple(optim["betas"])
    )
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, optim["milestones"], optim["gamma"])
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}


def sequence_windows(batch: Mapping, window: int, keys: tuple[str, ...]) -> dict[str, Tensor]:
    """The consecutive whole windows ``[N, window, ...]`` of a one-sequence batch (``N`` may be 0)."""
    frames = batch[keys[0]].shape[1]
    count = frames // window
    return {key: batch[key][0, : count * window].unflatten(0, (count, window)) for key in keys}


def body_loss_terms(
    pred6d: Tensor,
    batch: Mapping[str, Tensor],
    weights: Mapping[str, float],
    skeleton: Skeleton,
    tracked_joints: tuple[int, ...],
) -> dict[str, Tensor]:
    """The unweighted full-body terms with a non-zero weight: 6D reconstruction (the root weighted
    by ``root_weight``), 6D velocity, root-relative FK joints and the head-aligned wrists."""
    targets = batch["targets"]
    terms = {}
    if weights["rec"]:
        terms["rec"] = losses.rotation_reconstruction(pred6d, targets, weights["root_weight"])
    if weights["velocity"]:
        terms["velocity"] = losses.velocity(pred6d, targets)
    if weights["local_joints"] or weights["hands"]:
        with torch.autocast(pred6d.device.type, enabled=False):  # FK in float32
            rotmats = sixd_to_rotmat(pred6d.float())
            positions = losses.fk_positions(rotmats, skeleton)
        if weights["local_joints"]:
            terms["local_joints"] = losses.local_joints(positions, batch["positions"])
        if weights["hands"]:
            terms["hands"] = losses.hand_alignment(
                rotmats, batch["trackers"], skeleton, tracked_joints, positions
            )
    return terms


def check_weights(stage: str, weights: Mapping[str, float], terms: tuple[str, ...]) -> None:
    if any(v < 0 for v in weights.values()):
        raise ValueError(f"{stage}: loss weights must be >= 0, got {dict(weights)}")
    if not any(weights[term] for term in terms):
        raise ValueError(f"{stage}: every loss term has weight 0: {dict(weights)}")
