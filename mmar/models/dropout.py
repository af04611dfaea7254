"""Dropout whose CPU mask costs less than half of ATen's: three 16-bit draws from each random word.

ATen's CPU ``bernoulli_`` (what ``F.dropout`` draws its mask with) spends 4-6 ns an element in its
serial generator: 13 % of the TMT VQ-VAE's bf16 training step at the released sizes, more than all
of its layer norms and activations (docs/speed.md). Here ``random_()`` fills a third as many int64
words from the same generator (so ``torch.manual_seed`` and checkpointed RNG states govern it as
they govern ``F.dropout``), and each of a word's three low 16-bit fields is compared with
``round(p * 2**16)`` (the fourth is 15-bit: ``random_()`` leaves the sign bit 0). The probability
dropped is that threshold over 2**16, within 2**-17 of ``p``, and the kept values are scaled by
the inverse of its complement, so the expectation is the input's exactly. Every precision draws
the same masks, so bf16 and float32 training see the same dropout. Off the CPU (a fused kernel
there), on big-endian hosts and for a ``p`` that rounds to 1, ``F.dropout`` is used.

:data:`MASKS` names this draw in the cache key of a stage that trains with it
(``TokenizerSection.training_revision``): the tokenizer's residual, embedding and, on the CPU,
attention-weight dropouts.
"""

from __future__ import annotations

import sys

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LEVELS = 2**16
MASKS = "random-words-3x16, attention too"  # the draw, as a stage cache key names it
FIELDS = 3  # 16-bit fields of a random int64 word below its sign bit
SIGN = -(2**15)  # xor with it maps an int16's bits, read unsigned, onto the signed order


def keep_mask(shape: torch.Size, p: float, device: torch.device) -> tuple[Tensor, float]:
    """A boolean mask of ``shape``, each element kept with probability ``1 - q``, and ``q``: the
    drop probability it realises, ``round(p * 2**16) / 2**16``. Little-endian hosts only."""
    threshold = round(p * LEVELS)
    count = shape.numel()
    words = torch.empty(-(-count // FIELDS), dtype=torch.int64, device=device).random_()
    fields = words.view(torch.int16).view(-1, 4)[:, :FIELDS]  # little-endian: the low 48 bits
    keep = (fields ^ SIGN) >= threshold + SIGN  # unsigned field >= threshold
    return keep.view(-1)[:count].view(shape), threshold / LEVELS


def check_probability(p: float, name: str) -> None:
    if not 0.0 <= p < 1.0:
        raise ValueError(f"{name}: p must be in [0, 1), got {p}")


def dropout(x: Tensor, p: float, training: bool = True) -> Tensor:
    """``F.dropout(x, p, training)`` in distribution, with a faster mask on the CPU."""
    if not training or p == 0.0:
        return x
    check_probability(p, "dropout")
    if x.device.type != "cpu" or sys.byteorder != "little" or round(p * LEVELS) == LEVELS:
        return F.dropout(x, p, training)
    keep, dropped = keep_mask(x.shape, p, x.device)
    return x.mul(keep).mul_(1.0 / (1.0 - dropped))


class Dropout(nn.Module):
    """``nn.Dropout`` over :func:`dropout`."""

    def __init__(self, p: float) -> None:
        super().__init__()
        check_probability(p, "Dropout")
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"
