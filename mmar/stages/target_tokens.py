"""The frozen tokenizer's tokens of every training window, encoded once before MAN trains.

MAN's stage reads only the token indices of a batch's target windows (teacher forcing rebuilds its
inputs from them), the tokenizer is frozen, and a window's tokens depend on its frames alone. So the
tokens of every window a training sequence can yield are encoded once, when training starts, and a
batch looks its windows up by ``start`` (the first frame's row in the split, which
:class:`~mmar.data.datamodule.WindowDataset` gives every batch). Encoding each batch instead was 9 %
of MAN's bf16 step at the released sizes (docs/speed.md). Encoding every start once costs what
``frames / windows_per_sequence`` epochs of batches did (an epoch draws that many windows a
sequence, 500 in the release), and each later epoch gains it back. The encoder is the one a batch
would use (the stage's float32 fast path), so the tokens are the ones it would have encoded: a
kernel's rounding moves a latent by ~1e-7, far less than the gap between two codes' distances
(tests/stages). The table is ``int16`` (``int32`` for a codebook past 32768 codes), ``-1`` where no
window starts: 70 bytes a frame at the released 35 positions. Under DDP every rank fills the whole
table.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

CHUNK = 1024  # windows encoded at a time

Encode = Callable[[Tensor], list[Tensor]]  # windows [N, T, J, 6] -> per-scale indices [N, t_k]


class TargetTokens:
    """Token indices by window start: ``fill`` once, then ``lookup`` per batch."""

    def __init__(self) -> None:
        self.table: Tensor | None = None

    def clear(self) -> None:
        self.table = None

    @torch.no_grad()
    def fill(
        self, encode: Encode, targets: np.ndarray, starts: np.ndarray, window: int, codes: int
    ) -> None:
        """Encode the windows at ``starts`` of ``targets [frames, J, 6]`` (a split's rows) with a
        codebook of ``codes`` codes."""
        dtype = torch.int16 if codes <= 2**15 else torch.int32
        table = None
        for first in range(0, len(starts), CHUNK):
            chunk = starts[first : first + CHUNK]
            rows = (chunk[:, None] + np.arange(window)).reshape(-1)
            frames = torch.from_numpy(np.ascontiguousarray(targets[rows])).float()
            indices = torch.cat(encode(frames.reshape(len(chunk), window, *targets.shape[1:])), 1)
            if table is None:
                table = torch.full((len(targets), indices.shape[1]), -1, dtype=dtype)
            table[torch.from_numpy(chunk)] = indices.to(table.dtype)
        self.table = table

    def lookup(self, starts: Tensor | None, scales: tuple[int, ...]) -> list[Tensor] | None:
        """The per-scale indices of the windows at ``starts``; None without a table or starts."""
        if self.table is None or starts is None:
            return None
        tokens = self.table[starts.cpu()].long()
        if (tokens < 0).any():
            raise ValueError(
                "TargetTokens: a batch window starts where the table holds no window "
                "(it was filled from another split or window length)"
            )
        return list(tokens.to(starts.device).split(list(scales), dim=1))
