"""SAGE's part tokenizers ("Stratified Avatar Generation from Sparse Observations", CVPR 2024).

SAGE learns one discrete latent space per body part over 20-frame windows: the upper body (the root
and joints 3, 6, 9, 12-21: 14 joints) and the lower body (the root and the legs, joints 0, 1, 2, 4,
5, 7, 8, 10, 11: 9 joints). A part VQ-VAE (:class:`PartVQVAE`):

- encoder: per frame the part's 6D rotations and the window's trackers, flattened, -> Linear + sine
  positions -> ``enc_layers`` pre-norm Transformer layers (:class:`~mmar.models.transformer.TorchTransformerStack`) ->
  Linear(width -> code_dim): one latent per frame, ``z_e [B, 20, C]``;
- a plain vector quantiser (:class:`VectorQuantizer`) -> ``z_q [B, 20, C]``;
- decoder: ``z_q`` -> TorchTransformerStack -> Linear to the part's 6D rotations.

Published sizes: width 256, 4 + 4 layers, a 512 x 384 codebook. ``tokenizer="tmt"`` (the
``sage_tmt`` ablation) builds MotionMAR's TMT tokenizer over the part's joints instead
(:class:`~mmar.models.tokenizer.MotionTokenizer`: scales ``scales``, the encoder sees the motion
only, the decoder also the trackers).

**The latent the diffusion runs on** (:meth:`PartTokenizer.latent`) is the quantised per-frame code
vectors ``z_q [B, 20, C]`` of the window (TMT: its cumulative ``f_hat [B, 20, C]``, the sum of every
scale's upsampled codes), standardised per channel by the mean and standard deviation measured over
training windows once the tokenizer is trained (:meth:`PartTokenizer.set_latent_stats`). The
diffusion's unit-variance noise then meets a unit-variance signal whatever the codebook's scale.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mmar.body import GROUPS, NUM_JOINTS
from mmar.layout import ROT6D, TRACKER_DIM
from mmar.models.checks import check_heads, check_sizes
from mmar.models.quantizer import restart_codes
from mmar.models.tokenizer import MotionTokenizer, TokenizerConfig, TokenizerOutput
from mmar.models.transformer import TorchTransformerStack

PARTS: dict[str, tuple[int, ...]] = {
    "upper": (*GROUPS["root"], *GROUPS["upper"]),
    "lower": GROUPS["lower"],
}
TOKENIZERS = ("vqvae", "tmt")
STD_FLOOR = 1e-6  # a channel the data never moves is not blown up by the standardisation


@dataclass
class SageTokenizerConfig:
    """Both part tokenizers share these sizes; ``scales`` is the TMT's (a VQ-VAE has one scale,
    the window)."""

    tokenizer: str = "vqvae"  # vqvae (SAGE) | tmt (the sage_tmt ablation)
    tracker_joints: int = 3
    tracker_dim: int = TRACKER_DIM
    window: int = 20
    width: int = 256
    heads: int = 4
    enc_layers: int = 4
    dec_layers: int = 4
    ffn_ratio: int = 4
    dropout: float = 0.1
    code_dim: int = 384
    codebook_size: int = 512
    beta: float = 0.25  # commitment weight ||z_e - sg(z_q)||^2
    restart_after: int = 100  # re-initialise codes unused for this many training steps (0: never)
    scales: tuple[int, ...] = (5, 10, 20)

    def __post_init__(self) -> None:
        self.scales = tuple(int(s) for s in self.scales)
        if self.tokenizer not in TOKENIZERS:
            raise ValueError(
                f"SageTokenizerConfig.tokenizer must be one of {TOKENIZERS}, got {self.tokenizer!r}"
            )
        check_heads(self)
        check_sizes(self, ("tracker_joints", "tracker_dim", "window", "enc_layers", "dec_layers",
                           "ffn_ratio", "code_dim", "codebook_size"))  # fmt: skip
        if self.beta < 0 or self.restart_after < 0:
            raise ValueError(
                "SageTokenizerConfig: beta and restart_after must be >= 0, got "
                f"{self.beta}, {self.restart_after}"
            )

    def tmt_config(self, num_joints: int) -> TokenizerConfig:
        """The TMT tokenizer of a part: these sizes, the release's quantiser settings otherwise."""
        shared = {f.name for f in fields(TokenizerConfig)} & {f.name for f in fields(self)}
        return TokenizerConfig(
            num_joints=num_joints, **{name: getattr(self, name) for name in shared}
        )


def check_window(motion: Tensor, trackers: Tensor, config, where: str) -> None:
    """``motion [B, T, 22, 6]`` and ``trackers [B, T, J, D]`` of ``config``'s sizes."""
    expected = {
        "motion": (motion, (config.window, NUM_JOINTS, ROT6D)),
        "trackers": (trackers, (config.window, config.tracker_joints, config.tracker_dim)),
    }
    for name, (x, shape) in expected.items():
        if x.ndim != 4 or tuple(x.shape[1:]) != shape:
            raise ValueError(
                f"{where}: expected {name} [B, {', '.join(map(str, shape))}], got {tuple(x.shape)}"
            )


class VectorQuantizer(nn.Module):
    """Nearest code in L2; loss ``||sg(z_e) - z_q||^2 + beta ||z_e - sg(z_q)||^2``; straight-through.

    SAGE's plain lookup. The multi-scale quantiser with the single scale ``(20,)`` would not be one:
    it still smooths every code with its phi convolution (3 C^2 more weights) and matches on cosine
    similarity, the TMT's choices. ``restart_after > 0`` moves a code no frame has picked for that
    many training steps onto a random encoder output of the batch (a dead code can never win
    again on its own); under DDP the first process's codebook is then given to all.
    """

    def __init__(self, codebook_size: int, code_dim: int, beta: float, restart_after: int = 0):
        super().__init__()
        self.beta, self.restart_after = beta, restart_after
        self.codebook = nn.Embedding(codebook_size, code_dim)
        nn.init.uniform_(self.codebook.weight, -1.0 / codebook_size, 1.0 / codebook_size)
        self.register_buffer("unused_steps", torch.zeros(codebook_size, dtype=torch.long))

    def forward(self, z_e: Tensor) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        """``z_e [B, T, C]`` -> ``(z_q straight-through, vq loss, indices [B, T], statistics)``."""
        codes = self.codebook.weight
        with torch.no_grad():
            scores = 2 * z_e.float() @ codes.float().T - codes.float().square().sum(-1)
            indices = scores.argmax(dim=-1)
        z_q = self.codebook(indices)
        loss = F.mse_loss(z_q, z_e.detach()) + self.beta * F.mse_loss(z_e, z_q.detach())
        freq = torch.bincount(indices.flatten(), minlength=len(codes)).float() / indices.numel()
        stats = {
            "usage": (freq > 0).float().mean(),
            "perplexity": torch.special.entr(freq).sum().exp(),
        }
        if self.training and self.restart_after:
            stats["restarted"] = self._restart_dead(freq > 0, z_e.detach())
        return z_e + (z_q - z_e).detach(), loss, indices, stats

    @torch.no_grad()
    def _restart_dead(self, used: Tensor, z_e: Tensor) -> Tensor:
        self.unused_steps.add_(1).masked_fill_(used, 0)
        pool = z_e.reshape(-1, z_e.shape[-1])
        return restart_codes(self.codebook, self.unused_steps, self.restart_after, pool)


class PartVQVAE(nn.Module):
    """SAGE's VQ-VAE of one part: ``(part 6D [B, T, P, 6], trackers [B, T, J, D])`` -> output."""

    def __init__(self, config: SageTokenizerConfig, num_joints: int):
        super().__init__()
        self.config, self.num_joints = config, num_joints
        pose_dim = num_joints * ROT6D
        tracker_dim = config.tracker_joints * config.tracker_dim
        self.encoder = TorchTransformerStack(pose_dim + tracker_dim, config.enc_layers, config)
        self.to_code = nn.Linear(config.width, config.code_dim)
        self.quantizer = VectorQuantizer(
            config.codebook_size, config.code_dim, config.beta, config.restart_after
        )
        self.decoder = TorchTransformerStack(config.code_dim, config.dec_layers, config)
        self.head = nn.Linear(config.width, pose_dim)

    def encode(self, motion: Tensor, trackers: Tensor) -> Tensor:
        """The encoder's latents ``z_e [B, T, C]`` of the part's motion and the trackers."""
        return self.to_code(self.encoder(torch.cat([motion.flatten(2), trackers.flatten(2)], -1)))

    def forward(self, motion: Tensor, trackers: Tensor) -> TokenizerOutput:
        z_q, loss, indices, stats = self.quantizer(self.encode(motion, trackers))
        recon = self.head(self.decoder(z_q)).unflatten(-1, (self.num_joints, ROT6D))
        return TokenizerOutput(recon, loss, [indices], z_q, stats)


class PartTokenizer(nn.Module):
    """One part's tokenizer (SAGE's VQ-VAE or the TMT) and the standardisation of its latent."""

    def __init__(self, config: SageTokenizerConfig, joints: tuple[int, ...]):
        super().__init__()
        self.joints = joints
        if config.tokenizer == "tmt":
            self.net = MotionTokenizer(config.tmt_config(len(joints)))
        else:
            self.net = PartVQVAE(config, len(joints))
        self.register_buffer("latent_mean", torch.zeros(config.code_dim))
        self.register_buffer("latent_std", torch.ones(config.code_dim))

    def part(self, motion: Tensor) -> Tensor:
        """The part's joints ``[B, T, P, 6]`` of a full body ``[B, T, 22, 6]``."""
        return motion[..., self.joints, :]

    def forward(self, motion: Tensor, trackers: Tensor) -> TokenizerOutput:
        """The part of ``motion [B, T, 22, 6]`` through the tokenizer (``recon`` is the part's)."""
        check_window(motion, trackers, self.net.config, "PartTokenizer")
        return self.net(self.part(motion), trackers)

    def raw_latent(self, motion: Tensor, trackers: Tensor) -> Tensor:
        """``z_q`` (TMT: ``f_hat``) ``[B, T, C]`` of a window, without decoding it."""
        check_window(motion, trackers, self.net.config, "PartTokenizer")
        part = self.part(motion)
        if isinstance(self.net, MotionTokenizer):
            return self.net.indices_to_fhat(self.net.encode(part))
        return self.net.quantizer(self.net.encode(part, trackers))[0]

    def latent(self, motion: Tensor, trackers: Tensor) -> Tensor:
        """The standardised latent ``[B, T, C]`` of a window: what the diffusion generates."""
        return self.standardise(self.raw_latent(motion, trackers))

    def standardise(self, f_hat: Tensor) -> Tensor:
        return (f_hat - self.latent_mean) / self.latent_std

    @torch.no_grad()
    def set_latent_stats(self, total: Tensor, squares: Tensor, count: Tensor) -> None:
        """Per-channel sums of the raw latents (``total``, ``squares``) over ``count`` frames."""
        mean = total / count
        self.latent_mean.copy_(mean)
        self.latent_std.copy_(
            (squares / count - mean.square()).clamp_min(0).sqrt().clamp_min(STD_FLOOR)
        )


class SageTokenizers(nn.Module):
    """The upper- and lower-body tokenizers (``.upper``, ``.lower``), trained side by side."""

    def __init__(self, config: SageTokenizerConfig):
        super().__init__()
        self.config = config
        self.upper = PartTokenizer(config, PARTS["upper"])
        self.lower = PartTokenizer(config, PARTS["lower"])

    def parts(self) -> dict[str, PartTokenizer]:
        return {"upper": self.upper, "lower": self.lower}

    def reconstruct(self, motion: Tensor, trackers: Tensor) -> Tensor:
        """Both parts' reconstructions as one body ``[B, T, 22, 6]``; the root is the upper's
        (the lower part's root is written first and overwritten)."""
        body = torch.zeros_like(motion)
        for tokenizer in (self.lower, self.upper):
            body[..., tokenizer.joints, :] = tokenizer(motion, trackers).recon
        return body
