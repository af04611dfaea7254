"""SAGE ("Stratified Avatar Generation from Sparse Observations", CVPR 2024): the full-body decoder
and the whole predictor.

The pipeline (one 20-frame window of trackers at a time, the online protocol):

1. the upper-body denoiser samples the upper latent from the trackers (DDIM, 5 steps);
2. the lower-body denoiser samples the lower latent from the trackers and that upper latent;
3. the full-body decoder (:class:`FullBodyDecoder`) fuses both latents with the trackers into the
   22 joints' 6D rotations: per frame ``[upper latent, lower latent, trackers]`` -> Linear + sine
   positions -> ``layers`` pre-norm Transformer layers -> Linear to 22 x 6;
4. (in the pipeline, over the whole sequence) a unidirectional 2-layer GRU refiner, residual
   (:class:`~mmar.models.refiner.MotionRefiner` with ``bidirectional=False``).

The latents are the part tokenizers' standardised ones (:mod:`mmar.models.sage.vqvae`); the part
VQ-VAEs' own decoders only serve their training. The denoisers are in
:mod:`mmar.models.sage.diffusion`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mmar.body import NUM_JOINTS
from mmar.layout import ROT6D, TRACKER_DIM
from mmar.models.checks import check_heads, check_sizes
from mmar.models.sage.diffusion import LatentDenoiser
from mmar.models.transformer import TorchTransformerStack


@dataclass
class FullBodyDecoderConfig:
    latent_dim: int = 384  # each part's latent size (the tokenizers' code_dim)
    tracker_joints: int = 3
    tracker_dim: int = TRACKER_DIM
    window: int = 20
    width: int = 256
    heads: int = 4
    layers: int = 4
    ffn_ratio: int = 4
    dropout: float = 0.1

    def __post_init__(self) -> None:
        check_heads(self)
        check_sizes(self, ("latent_dim", "tracker_joints", "tracker_dim", "window", "layers",
                           "ffn_ratio"))  # fmt: skip


class FullBodyDecoder(nn.Module):
    """``decoder(upper [B, T, C], lower [B, T, C], trackers [B, T, J, D]) -> [B, T, 22, 6]``."""

    def __init__(self, config: FullBodyDecoderConfig):
        super().__init__()
        self.config = config
        inputs = 2 * config.latent_dim + config.tracker_joints * config.tracker_dim
        self.stack = TorchTransformerStack(inputs, config.layers, config)
        self.head = nn.Linear(config.width, NUM_JOINTS * ROT6D)

    def forward(self, upper: Tensor, lower: Tensor, trackers: Tensor) -> Tensor:
        c = self.config
        expected = {
            "upper": (upper, (c.window, c.latent_dim)),
            "lower": (lower, (c.window, c.latent_dim)),
            "trackers": (trackers, (c.window, c.tracker_joints, c.tracker_dim)),
        }
        for name, (x, shape) in expected.items():
            if tuple(x.shape[1:]) != shape:
                raise ValueError(
                    f"FullBodyDecoder: expected {name} [B, {', '.join(map(str, shape))}], "
                    f"got {tuple(x.shape)}"
                )
        x = torch.cat([upper, lower, trackers.flatten(2)], dim=-1)
        return self.head(self.stack(x)).unflatten(-1, (NUM_JOINTS, ROT6D))


def check_compatible(
    upper: LatentDenoiser, lower: LatentDenoiser, decoder: FullBodyDecoder
) -> None:
    """The three networks chain: latent sizes, trackers and window must agree."""
    u, lo, d = upper.config, lower.config, decoder.config
    problems = []
    if u.cond_latent_dim:
        problems.append(
            f"the upper denoiser takes an upper latent (cond_latent_dim={u.cond_latent_dim})"
        )
    if lo.cond_latent_dim != u.latent_dim:
        problems.append(
            f"the lower denoiser takes a {lo.cond_latent_dim}-value upper latent, the upper one "
            f"makes {u.latent_dim}"
        )
    if not u.latent_dim == lo.latent_dim == d.latent_dim:
        problems.append(
            f"latent sizes: upper {u.latent_dim}, lower {lo.latent_dim}, decoder {d.latent_dim}"
        )
    for field in ("tracker_joints", "tracker_dim", "window"):
        values = {getattr(x, field) for x in (u, lo, d)}
        if len(values) > 1:
            problems.append(f"{field} differs: upper {getattr(u, field)}, lower "
                            f"{getattr(lo, field)}, decoder {getattr(d, field)}")  # fmt: skip
    if problems:
        raise ValueError(f"the SAGE networks do not fit together: {'; '.join(problems)}")


# How the online predictor draws each window's initial noise (SagePredictor).
NOISE = {
    "fresh": "each window from its own noise (a per-window sampler; consecutive frames independent)",
    "shared": "every window from the same noise (a deterministic map from trackers to pose)",
}


@torch.no_grad()
def sample_latents(
    upper: LatentDenoiser,
    lower: LatentDenoiser,
    trackers: Tensor,
    steps: int = 5,
    generator: torch.Generator | None = None,
    shared: bool = False,
) -> tuple[Tensor, Tensor]:
    """The stratified sampling: the upper latent from the trackers, then the lower one from the
    trackers and that upper latent (``[N, 20, C]`` each, DDIM in ``steps`` steps; ``shared``:
    each denoiser starts every window from the same noise)."""
    training = [name for name, net in (("upper", upper), ("lower", lower)) if net.training]
    if training:
        raise RuntimeError(
            f"sample_latents: the {' and '.join(training)} denoiser is in training mode; "
            "call .eval() first"
        )
    upper_latent = upper.sample(trackers, None, steps, generator, shared)
    return upper_latent, lower.sample(trackers, upper_latent, steps, generator, shared)


class SagePredictor(nn.Module):
    """``trackers [N, 20, J, D] -> [N, 20, 22, 6]``: DDIM upper -> DDIM lower -> full-body decoder.

    The denoisers must be in eval mode when it runs; ``train()`` leaves every network in eval
    mode (the decoder stage validates with a predictor around its live decoder and never trains
    through it). ``seed`` fixes the initial noise: the generator is created on the first call's
    device and advances from call to call, so a run is reproducible as a whole (:meth:`reseed`
    starts it again); ``None`` draws from the global RNG.

    ``noise`` (see :data:`NOISE`): ``fresh`` starts each window's DDIM from its own noise, so
    consecutive windows of the online protocol are independent samples and their last frames
    jitter; ``shared`` starts every window, of every call, from the same noise (drawn from
    ``seed``, 0 if None), which makes the predictor a deterministic map from trackers to pose.
    """

    def __init__(
        self,
        upper: LatentDenoiser,
        lower: LatentDenoiser,
        decoder: FullBodyDecoder,
        steps: int = 5,
        seed: int | None = None,
        noise: str = "fresh",
    ):
        super().__init__()
        check_compatible(upper, lower, decoder)
        if noise not in NOISE:
            raise ValueError(f"SagePredictor: noise must be one of {list(NOISE)}, got {noise!r}")
        self.upper, self.lower, self.decoder = upper, lower, decoder
        self.steps, self.seed, self.noise = steps, seed, noise
        self._rng: torch.Generator | None = None

    @property
    def window(self) -> int:
        return self.decoder.config.window

    @property
    def tracker_joints(self) -> int:
        return self.decoder.config.tracker_joints

    def train(self, mode: bool = True) -> SagePredictor:
        return super().train(False)

    def reseed(self) -> None:
        """Draw the noise from the seed again, as if no window had been predicted yet."""
        self._rng = None

    def _draws(self, device: torch.device) -> torch.Generator | None:
        if self.noise == "shared":  # the same draws at every call
            return torch.Generator(device).manual_seed(0 if self.seed is None else self.seed)
        if self.seed is None:
            return None
        if self._rng is None or self._rng.device != device:
            self._rng = torch.Generator(device).manual_seed(self.seed)
        return self._rng

    def latents(self, trackers: Tensor) -> tuple[Tensor, Tensor]:
        """The sampled ``(upper, lower)`` latents ``[N, 20, C]`` of the windows."""
        generator = self._draws(trackers.device)
        shared = self.noise == "shared"
        return sample_latents(self.upper, self.lower, trackers, self.steps, generator, shared)

    def forward(self, trackers: Tensor) -> Tensor:
        return self.decoder(*self.latents(trackers), trackers)
