"""The TMT VQ-VAE (docs/model.md): a motion window to a multi-scale token pyramid and back.

Encoder: Linear(22 * 6 -> width) + sine positions -> ``enc_layers`` Transformer layers -> LayerNorm
-> bias-free Linear(width -> width) -> Linear(width -> code_dim). The multi-scale quantiser
(:mod:`mmar.models.quantizer`) turns that into per-scale indices and ``f_hat``. Decoder (the
released version): Linear(J * 18 -> code_dim) on the trackers, concatenated after ``f_hat``, ->
Linear(2 * code_dim -> width) -> embedding dropout + sine positions -> ``dec_layers`` layers ->
LayerNorm -> bias-free Linear -> Linear, ReLU, Linear to 22 * 6 (the release's body regression
head: ReLU, while its Transformer MLPs use exact GELU). ``decoder_trackers=False`` drops the
tracker input.

The stacks are :class:`~mmar.models.transformer.TransformerStack` (GPT-style pre-norm blocks with
the release's dropout layout and N(0, 0.02) init). :mod:`mmar.official` maps the release's
checkpoint onto these modules; its outputs are reproduced to 1e-5 (tests/official/).

The defaults are the S1/S2 preset; S3 is ``codebook_size=2048, code_dim=256, enc_layers=6,
dec_layers=6``. ``continuous=True`` is the ``continuous_ae`` ablation (see the quantiser).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

from mmar.layout import ROT6D, TRACKER_DIM
from mmar.models.checks import check_heads, check_sizes
from mmar.models.quantizer import MultiScaleQuantizer, QuantizerConfig
from mmar.models.transformer import TransformerStack


@dataclass
class TokenizerConfig(QuantizerConfig):
    """The network fields; the quantiser's (code_dim, codebook_size, scales, ...) are inherited."""

    num_joints: int = 22
    tracker_joints: int = 3  # J: 3 (S1/S3) or 4 (S2)
    tracker_dim: int = TRACKER_DIM  # values per tracker: 18, or 19 with a device validity mask
    window: int = 20
    width: int = 512
    heads: int = 4
    enc_layers: int = 4
    dec_layers: int = 4
    dropout: float = 0.1
    ffn_ratio: int = 4
    decoder_trackers: bool = True
    hierarchy: str = "temporal"  # "spatial": mmar.models.spatial.SpatialTokenizerConfig
    levels: Any = None  # the spatial hierarchy's body parts (group names or joint lists)

    def __post_init__(self) -> None:
        if self.hierarchy != "temporal":
            raise ValueError(
                f"TokenizerConfig is the temporal hierarchy, got hierarchy={self.hierarchy!r}; "
                "the spatial one is mmar.models.spatial.SpatialTokenizerConfig"
            )
        if self.levels is not None:
            raise ValueError(
                f"TokenizerConfig: levels are the spatial hierarchy's, got {self.levels}"
            )
        super().__post_init__()
        if self.scales[-1] != self.window:
            raise ValueError(
                f"TokenizerConfig: the finest scale must be the window {self.window}, "
                f"got scales {self.scales}"
            )
        check_heads(self)
        check_sizes(self, ("num_joints", "tracker_joints", "tracker_dim", "enc_layers",
                           "dec_layers", "ffn_ratio"))  # fmt: skip

    def quantizer_config(self) -> QuantizerConfig:
        return QuantizerConfig(**{f.name: getattr(self, f.name) for f in fields(QuantizerConfig)})


@dataclass
class TokenizerOutput:
    recon: Tensor  # [B, T, 22, 6]
    vq_loss: Tensor  # 0-d
    indices: list[Tensor]  # per scale [B, t_k] (continuous: latents [B, t_k, C])
    f_hat: Tensor  # [B, T, C]
    stats: dict[str, Tensor]
    level_loss: Tensor | None = None  # the spatial hierarchy's per-level reconstructions (0-d)


class MotionTokenizer(nn.Module):
    quantizer_class = MultiScaleQuantizer  # built from config.quantizer_config()

    def __init__(self, config: TokenizerConfig):
        super().__init__()
        self.config = config
        pose_dim = config.num_joints * ROT6D
        code_dim, width = config.code_dim, config.width
        self.encoder = TransformerStack(pose_dim, config.enc_layers, config)
        self.to_code = nn.Linear(width, code_dim)
        self.quantizer = self.quantizer_class(config.quantizer_config())
        self.tracker_proj = None
        if config.decoder_trackers:
            self.tracker_proj = nn.Linear(config.tracker_joints * config.tracker_dim, code_dim)
        decoder_in = 2 * code_dim if config.decoder_trackers else code_dim
        self.decoder = TransformerStack(decoder_in, config.dec_layers, config, embed_dropout=True)
        self.head = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, pose_dim))

    def forward(self, motion: Tensor, trackers: Tensor | None = None) -> TokenizerOutput:
        quantized = self.quantizer(self._latents(motion))
        recon = self.decode(quantized.f_hat, trackers)
        return TokenizerOutput(
            recon, quantized.vq_loss, quantized.indices, quantized.f_hat, quantized.stats
        )

    def encode(self, motion: Tensor, trackers: Tensor | None = None) -> list[Tensor]:
        """Per-scale indices ``[B, t_k]`` (continuous: latents ``[B, t_k, C]``).

        ``trackers`` is accepted for symmetry with ``forward``; the encoder sees only the motion.
        """
        return self.quantizer.encode(self._latents(motion))

    def decode(self, f_hat: Tensor, trackers: Tensor | None = None) -> Tensor:
        """``f_hat [B, T, C]`` (and the window's ``trackers [B, T, J, 18]``) -> ``[B, T, 22, 6]``."""
        x = f_hat
        if self.tracker_proj is not None:
            if trackers is None:
                raise ValueError("decode: this decoder takes the trackers (decoder_trackers=True)")
            self._check_window(
                trackers, (self.config.tracker_joints, self.config.tracker_dim), "trackers"
            )
            x = torch.cat([f_hat, self.tracker_proj(trackers.flatten(2))], dim=-1)
        pose = self.head(self.decoder(x))
        return pose.unflatten(-1, (self.config.num_joints, ROT6D))

    def indices_to_fhat(self, indices: list[Tensor]) -> Tensor:
        return self.quantizer.indices_to_fhat(indices)

    def next_scale_inputs(self, indices: list[Tensor]) -> Tensor:
        return self.quantizer.next_scale_inputs(indices)

    def logits_to_fhat(
        self, logits: list[Tensor], mode: str = "argmax", tau: float = 1.0, **sampling
    ) -> Tensor:
        """See :meth:`MultiScaleQuantizer.logits_to_fhat` (``sampling``: top_k, top_p, generator)."""
        return self.quantizer.logits_to_fhat(logits, mode, tau, **sampling)

    def _latents(self, motion: Tensor) -> Tensor:
        self._check_window(motion, (self.config.num_joints, ROT6D), "motion")
        return self.to_code(self.encoder(motion.flatten(2)))

    def _check_window(self, x: Tensor, trailing: tuple[int, int], name: str) -> None:
        expected = (self.config.window, *trailing)
        if x.ndim != 4 or tuple(x.shape[1:]) != expected:
            shape = ", ".join(map(str, expected))
            raise ValueError(f"MotionTokenizer: expected {name} [B, {shape}], got {tuple(x.shape)}")
