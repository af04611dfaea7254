"""Multi-scale residual quantiser over time: the token pyramid of the TMT VQ-VAE (docs/model.md).

For each scale ``t_k`` (coarse to fine, the last one is the window ``T``) the residual of the
encoder output is resampled to ``t_k`` frames, matched to the nearest entry of ONE codebook shared
by all scales, embedded (the raw code vector), resampled back to ``T``, smoothed by ``phi``
(``h <- 0.5 h + 0.5 Conv1d_k3(h)``), added to ``f_hat`` and subtracted from the residual.

The VQ loss, per scale on the cumulative ``f_hat`` and averaged over scales, is
``beta ||sg(f_hat) - f||^2 + ||f_hat - sg(f)||^2``; the loop itself runs on a detached copy of
``f``, so the codebook and ``phi`` learn through the VQ loss only and the output is
straight-through.

``phi`` sharing: the release builds 4 convs and picks one by the scale's relative position, which
leaves a conv that never trains with 3 scales. Here ``min(K, phi_share)`` convs are built and scale
``k`` uses conv ``round_half_up(k / (K - 1) * (n - 1))``: a monotone map with steps of at most
one, from 0 to ``n - 1``, so every conv is used by some scale for any schedule (with the default 4
and up to 4 scales each scale has its own conv, as the release has in effect for 3 scales).

The continuous variant (``continuous=True``, the ``continuous_ae`` ablation) keeps the same pyramid
without a codebook: a scale's latent is the residual resampled to ``t_k`` (what would have been
quantised), the loop runs on ``f`` itself (so gradients reach the encoder and ``phi`` through the
decoder) and the VQ loss is 0. Its "indices" are these latents ``[B, t_k, C]`` and its "logits" are
latents predicted by MAN: :meth:`MultiScaleQuantizer.logits_to_codes` returns them unchanged
whatever the decoding mode, since a regressed latent has no distribution to sample or soften.

Scale indices ``k`` are 0-based, as in the ``indices`` lists.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mmar.distributed import rows_of_all_ranks, sum_over_ranks

DISTANCES = ("cosine", "l2")
RESAMPLE_MODES = ("linear", "nearest", "area")
DECODE_MODES = ("argmax", "sample", "soft")


@dataclass
class QuantizerConfig:
    code_dim: int = 64
    codebook_size: int = 1024
    scales: tuple[int, ...] = (5, 10, 20)  # strictly increasing; the last one is the window T
    distance: str = "cosine"  # how the nearest code is matched: "cosine" | "l2"
    resample: str = "linear"  # F.interpolate mode between scales: "linear" | "nearest" | "area"
    beta: float = 1.0  # weight of the commitment term ||sg(f_hat) - f||^2
    phi_share: int = 4  # phi convs built (at most one per scale), shared by neighbouring scales
    phi_ratio: float = 0.5  # h <- (1 - r) h + r Conv1d_k3(h)
    continuous: bool = False  # the continuous_ae ablation: no codebook, latents instead of indices
    restart_after: int = 0  # re-initialise codes unused for this many training steps (0: never)
    usage_decay: float = 0.99  # EMA decay of the per-scale code-usage statistics

    def __post_init__(self) -> None:
        self.scales = tuple(int(s) for s in self.scales)
        name = type(self).__name__
        if not self.scales or self.scales[0] < 1 or list(self.scales) != sorted(set(self.scales)):
            raise ValueError(f"{name}.scales must be strictly increasing, got {self.scales}")
        for field, allowed in (("distance", DISTANCES), ("resample", RESAMPLE_MODES)):
            if getattr(self, field) not in allowed:
                value = getattr(self, field)
                raise ValueError(f"{name}.{field} must be one of {allowed}, got {value!r}")
        for field in ("code_dim", "codebook_size", "phi_share"):
            if getattr(self, field) < 1:
                raise ValueError(f"{name}.{field} must be >= 1, got {getattr(self, field)}")
        if self.restart_after < 0 or self.beta < 0 or not 0 <= self.usage_decay < 1:
            raise ValueError(
                f"{name}: need restart_after >= 0, beta >= 0 and 0 <= usage_decay < 1, got "
                f"{self.restart_after}, {self.beta}, {self.usage_decay}"
            )


@dataclass
class QuantizerOutput:
    f_hat: Tensor  # [B, T, C]; straight-through (continuous: exact, with gradient)
    vq_loss: Tensor  # 0-d
    indices: list[Tensor]  # per scale [B, t_k] (continuous: latents [B, t_k, C])
    stats: dict[str, Tensor]  # "usage/<t_k>", "usage_ema/<t_k>", "perplexity/<t_k>" (VQ only)


@torch.no_grad()
def restart_codes(codebook: nn.Embedding, unused_steps: Tensor, after: int, pool: Tensor) -> Tensor:
    """Move the codes unused for ``after`` steps onto random rows of ``pool [N, C]``; the number
    moved. Under DDP rank 0's codebook and counters then go to every rank, so all ranks keep one
    codebook whatever rows each drew."""
    dead = (unused_steps >= after).nonzero().squeeze(1)
    if dead.numel():
        pick = torch.randint(len(pool), (dead.numel(),), device=pool.device)
        codebook.weight[dead] = pool[pick].to(codebook.weight.dtype)
        unused_steps[dead] = 0
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.broadcast(codebook.weight.data, 0)
        torch.distributed.broadcast(unused_steps, 0)
    return torch.tensor(float(dead.numel()), device=pool.device)


def resample(x: Tensor, size: int, mode: str = "linear") -> Tensor:
    """``[B, L, C] -> [B, size, C]`` along time; a length already equal to ``size`` is untouched."""
    if x.shape[1] == size:
        return x
    options = {"align_corners": False} if mode == "linear" else {}
    return F.interpolate(x.transpose(1, 2), size=size, mode=mode, **options).transpose(1, 2)


def at_least_fp32(x: Tensor) -> Tensor:
    """Half precision raised to float32; float32 and float64 as they are."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def phi_index(k: int, num_scales: int, num_phi: int) -> int:
    """The conv of scale ``k``: its relative position ``k / (K - 1)`` rounded half up onto ``n``."""
    if num_scales == 1:
        return 0
    return (2 * k * (num_phi - 1) + num_scales - 1) // (2 * (num_scales - 1))


class Phi(nn.Conv1d):
    """The residual smoothing of an upsampled embedding: ``h <- (1 - r) h + r Conv1d_k3(h)``."""

    def __init__(self, dim: int, ratio: float):
        super().__init__(dim, dim, kernel_size=3, padding=1)
        self.ratio = ratio

    def forward(self, h: Tensor) -> Tensor:
        smoothed = super().forward(h.transpose(1, 2)).transpose(1, 2)
        return (1 - self.ratio) * h + self.ratio * smoothed


def mask_top_k(logits: Tensor, top_k: int) -> Tensor:
    """Keep the ``top_k`` largest logits (0 keeps all)."""
    if not 0 < top_k < logits.shape[-1]:
        return logits
    kth = logits.topk(top_k, dim=-1).values[..., -1:]
    return logits.masked_fill(logits < kth, float("-inf"))


def mask_top_p(logits: Tensor, top_p: float) -> Tensor:
    """Keep the smallest set of most likely codes whose probability reaches ``top_p``."""
    if top_p >= 1.0:
        return logits
    sorted_logits, order = logits.sort(dim=-1, descending=True)
    probs = sorted_logits.softmax(dim=-1)
    # A code is dropped once the codes ranked above it already hold top_p: the first always stays.
    drop_sorted = probs.cumsum(dim=-1) - probs >= top_p
    drop = torch.zeros_like(drop_sorted).scatter(-1, order, drop_sorted)
    return logits.masked_fill(drop, float("-inf"))


def sample_indices(
    logits: Tensor,
    tau: float = 1.0,
    top_k: int = 0,
    top_p: float = 1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Draw one code per position from ``softmax(logits / tau)`` over the top-k (then top-p)."""
    if tau <= 0 or top_k < 0 or not 0 < top_p <= 1:
        raise ValueError(
            f"sample_indices: need tau > 0, top_k >= 0, 0 < top_p <= 1, got {tau}, {top_k}, {top_p}"
        )
    logits = mask_top_p(mask_top_k(at_least_fp32(logits) / tau, top_k), top_p)
    probs = logits.softmax(dim=-1).reshape(-1, logits.shape[-1])
    return torch.multinomial(probs, 1, generator=generator).view(logits.shape[:-1])


class MultiScaleQuantizer(nn.Module):
    def __init__(self, config: QuantizerConfig):
        super().__init__()
        self.config = config
        self.scales = config.scales
        self.num_scales = len(config.scales)
        self.labels = tuple(str(t) for t in config.scales)  # a scale's name in the statistics
        num_phi = min(self.num_scales, config.phi_share)
        self.phis = nn.ModuleList(Phi(config.code_dim, config.phi_ratio) for _ in range(num_phi))
        self.phi_of_scale = tuple(
            phi_index(k, self.num_scales, num_phi) for k in range(self.num_scales)
        )
        self.codebook: nn.Embedding | None = None
        if not config.continuous:
            size = config.codebook_size
            # The embedding's default N(0, 1), as the release leaves it (VAR's own uniform init in
            # +-1/V is never called there); matching is by cosine, so only directions matter.
            self.codebook = nn.Embedding(size, config.code_dim)
            self.register_buffer("usage_ema", torch.zeros(self.num_scales, size))
            self.register_buffer("unused_steps", torch.zeros(size, dtype=torch.long))

    # --- the residual loop -------------------------------------------------------------------

    def forward(self, f: Tensor) -> QuantizerOutput:
        f = at_least_fp32(f)  # loop, loss and straight-through output in fp32 (see _residual_loop)
        targets, indices, f_hats = self._residual_loop(f)
        if self.codebook is None:
            return QuantizerOutput(f_hats[-1], f.new_zeros(()), indices, {})
        beta = self.config.beta
        with torch.autocast(f.device.type, enabled=False):
            losses = [
                beta * F.mse_loss(fh.detach(), f) + F.mse_loss(fh, f.detach()) for fh in f_hats
            ]
        # Value exactly f_hat, gradient exactly the identity (f - sg(f) is exactly zero).
        f_hat = f_hats[-1].detach() + (f - f.detach())
        stats = self._track(indices, targets)
        return QuantizerOutput(f_hat, torch.stack(losses).mean(), indices, stats)

    def encode(self, f: Tensor) -> list[Tensor]:
        """Per-scale indices (continuous: latents) of ``f [B, T, C]``; no loss, no statistics."""
        return self._residual_loop(f)[1]

    def _residual_loop(self, f: Tensor) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
        """Per scale: the resampled residual, its index (or latent) and the cumulative f_hat.

        In float32 with autocast off, as the release runs it: a half-precision residual would
        pick other codes than the float32 ones that the generator is trained to predict.
        """
        self._check_latents(f, "quantizer")
        continuous = self.codebook is None
        with torch.autocast(f.device.type, enabled=False):
            residual = at_least_fp32(f if continuous else f.detach())
            f_hat = torch.zeros_like(residual)
            targets, indices, f_hats = [], [], []
            for k, size in enumerate(self.scales):
                target = resample(residual, size, self.config.resample)
                index = target if continuous else self._nearest(target)
                h = self._lift(k, self.codes(index))
                f_hat = f_hat + h
                residual = residual - (h if continuous else h.detach())
                targets.append(target)
                indices.append(index)
                f_hats.append(f_hat)
        return targets, indices, f_hats

    @torch.no_grad()
    def _nearest(self, target: Tensor) -> Tensor:
        x, codes = at_least_fp32(target), at_least_fp32(self.codebook.weight)
        if self.config.distance == "cosine":
            scores = F.normalize(x, dim=-1) @ F.normalize(codes, dim=-1).T
        else:  # -||x - e||^2 up to the per-row constant ||x||^2
            scores = 2 * x @ codes.T - codes.square().sum(-1)
        return scores.argmax(dim=-1)

    def _lift(self, k: int, codes_k: Tensor) -> Tensor:
        """Scale ``k``'s codes ``[B, t_k, C]`` as their contribution to ``f_hat [B, T, C]``."""
        self._check_scale(k)
        expected = (self.scales[k], self.config.code_dim)
        if codes_k.ndim != 3 or tuple(codes_k.shape[1:]) != expected:
            raise ValueError(
                f"scale {k}: expected codes [B, {expected[0]}, {expected[1]}], "
                f"got {tuple(codes_k.shape)}"
            )
        upsampled = resample(codes_k, self.scales[-1], self.config.resample)
        return self.phis[self.phi_of_scale[k]](upsampled)

    # --- codebook health ---------------------------------------------------------------------

    @torch.no_grad()
    def _track(self, indices: list[Tensor], targets: list[Tensor]) -> dict[str, Tensor]:
        size = self.config.codebook_size
        counts = torch.stack([torch.bincount(i.flatten(), minlength=size) for i in indices])
        stats = {}
        if self.training:
            # Under DDP the statistics and the restart pool are the global batch's (every rank
            # holds a consecutive share of it), so the codebook is one process's on every rank.
            counts = sum_over_ranks(counts)
        freq = counts.float() / counts.sum(-1, keepdim=True)
        if self.training:
            self.usage_ema.lerp_(freq, 1 - self.config.usage_decay)
            self.unused_steps.add_(1).masked_fill_(counts.sum(0) > 0, 0)
            if self.config.restart_after:
                pool = [t.reshape(len(t), -1, self.config.code_dim) for t in targets]
                pool = torch.cat([rows_of_all_ranks(t).flatten(0, 1) for t in pool])
                stats["restarted"] = self._restart_dead(pool)
        # As VAR counts a code "in use": its EMA share is at least 1% of a uniform share.
        ema = self.usage_ema
        ema_used = (ema > 0) & (ema >= ema.sum(-1, keepdim=True) * 0.01 / size)
        for k, label in enumerate(self.labels):
            stats[f"usage/{label}"] = (counts[k] > 0).float().mean()
            stats[f"usage_ema/{label}"] = ema_used[k].float().mean()
            stats[f"perplexity/{label}"] = torch.special.entr(freq[k]).sum().exp()
        return stats

    def _restart_dead(self, pool: Tensor) -> Tensor:
        """Re-initialise codes unused for ``restart_after`` steps from rows of ``pool``, what was
        matched this step (the residuals at every scale): a restarted code sits where the data is."""
        return restart_codes(self.codebook, self.unused_steps, self.config.restart_after, pool)

    # --- step-by-step API for the generator (MAN) -------------------------------------------

    def codes(self, indices_k: Tensor) -> Tensor:
        """Codebook lookup ``[B, t_k] -> [B, t_k, C]`` (continuous: the latents themselves)."""
        if self.codebook is None:
            return indices_k
        if indices_k.dtype.is_floating_point:
            raise TypeError(f"codes: expected integer code indices, got {indices_k.dtype}")
        return self.codebook(indices_k)

    def add_scale(self, k: int, f_hat: Tensor | None, codes_k: Tensor) -> Tensor:
        """``f_hat`` plus scale ``k``'s contribution (``f_hat=None`` starts from zero)."""
        h = self._lift(k, codes_k)
        return h if f_hat is None else f_hat + h

    def next_input(self, k: int, f_hat: Tensor) -> Tensor:
        """``f_hat [B, T, C]`` (scales <= k) resampled to scale ``k + 1``: MAN's next inputs."""
        self._check_scale(k)
        if k == self.num_scales - 1:
            raise ValueError(f"next_input: scale {k} is the finest of {self.scales}, none follows")
        self._check_latents(f_hat, "next_input")
        return resample(f_hat, self.scales[k + 1], self.config.resample)

    def indices_to_fhat(self, indices: list[Tensor]) -> Tensor:
        self._check_num_scales(indices, "indices_to_fhat")
        f_hat = None
        for k, index in enumerate(indices):
            f_hat = self.add_scale(k, f_hat, self.codes(index))
        return f_hat

    def next_scale_inputs(self, indices: list[Tensor]) -> Tensor:
        """Teacher-forcing inputs ``[B, L - t_1, C]``: f_hat of scales <= k at scale k + 1."""
        self._check_num_scales(indices, "next_scale_inputs")
        f_hat, inputs = None, []
        for k in range(self.num_scales - 1):
            f_hat = self.add_scale(k, f_hat, self.codes(indices[k]))
            inputs.append(self.next_input(k, f_hat))
        if not inputs:  # a single scale: MAN sees only its start tokens
            return self.codes(indices[0])[:, :0]
        return torch.cat(inputs, dim=1)

    def logits_to_codes(
        self,
        logits: Tensor,
        mode: str = "argmax",
        tau: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Code vectors ``[B, t_k, C]`` from MAN's ``logits [B, t_k, V]`` (see the module doc)."""
        if mode not in DECODE_MODES:
            raise ValueError(f"logits_to_codes: mode must be one of {DECODE_MODES}, got {mode!r}")
        width = self.config.code_dim if self.codebook is None else self.config.codebook_size
        if logits.shape[-1] != width:
            what = "latents" if self.codebook is None else "logits"
            raise ValueError(
                f"logits_to_codes: expected {what} [..., {width}], got {tuple(logits.shape)}"
            )
        if self.codebook is None:
            return logits
        if mode == "argmax":
            return self.codebook(logits.argmax(dim=-1))
        if mode == "sample":
            return self.codebook(sample_indices(logits, tau, top_k, top_p, generator))
        if tau <= 0:
            raise ValueError(f"logits_to_codes: soft decoding needs tau > 0, got {tau}")
        probs = (mask_top_k(at_least_fp32(logits), top_k) / tau).softmax(dim=-1)
        return probs.to(self.codebook.weight.dtype) @ self.codebook.weight

    def logits_to_fhat(
        self,
        logits: list[Tensor],
        mode: str = "argmax",
        tau: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """``f_hat [B, T, C]`` from per-scale logits, each scale decoded by ``logits_to_codes``."""
        self._check_num_scales(logits, "logits_to_fhat")
        f_hat = None
        for k, scale_logits in enumerate(logits):
            codes = self.logits_to_codes(scale_logits, mode, tau, top_k, top_p, generator)
            f_hat = self.add_scale(k, f_hat, codes)
        return f_hat

    # --- input checks -----------------------------------------------------------------------

    def _check_latents(self, f: Tensor, where: str) -> None:
        expected = (self.scales[-1], self.config.code_dim)
        if f.ndim != 3 or tuple(f.shape[1:]) != expected:
            raise ValueError(
                f"{where}: expected latents [B, {expected[0]}, {expected[1]}], got {tuple(f.shape)}"
            )

    def _check_scale(self, k: int) -> None:
        if not 0 <= k < self.num_scales:
            raise ValueError(f"scale index {k} out of range for scales {self.scales}")

    def _check_num_scales(self, per_scale: list[Tensor], where: str) -> None:
        if len(per_scale) != self.num_scales:
            raise ValueError(
                f"{where}: expected {self.num_scales} scales {self.scales}, got {len(per_scale)}"
            )
