"""The Transformer stacks of the TMT VQ-VAE (GPT-style pre-norm blocks) and of SAGE's networks.

One stack: Linear(in -> width) [-> embedding dropout] + sine positions -> ``num_layers`` blocks ->
LayerNorm -> bias-free Linear(width -> width). A block is ``x + drop(attn(LN(x)))`` then
``x + drop(mlp(LN(x)))`` with an exact-GELU MLP of ratio ``ffn_ratio``.

Dropout follows the release's layout (issue 12): the attention weights and both residual branches
are dropped, the MLP's hidden layer is not; the decoder stack also drops its input embedding
before the positions are added (``embed_dropout=True``). The residual and embedding dropouts draw
their masks with :mod:`mmar.models.dropout` (F.dropout's distribution, a faster CPU mask). Every
Linear weight inside the blocks and the output Linear start at N(0, 0.02) with zero biases, as the
release initialises its VQ-VAE stacks (minGPT's init). The input Linear is outside what the
release initialises (its ``emb`` / ``post_quant_emb`` sit beside the stacks), so it keeps
PyTorch's default.
"""

from __future__ import annotations

import math
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mmar.models.dropout import Dropout, dropout

INIT_STD = 0.02


class StackConfig(Protocol):
    width: int
    heads: int
    ffn_ratio: int
    dropout: float
    window: int


def sinusoidal_positions(length: int, dim: int) -> Tensor:
    """The fixed sine/cosine position table ``[length, dim]`` of "Attention is all you need"."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    frequency = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(1e4) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency)[:, : dim // 2]
    return table


class SelfAttention(nn.Module):
    """Bidirectional multi-head attention, ``1/sqrt(d)`` scaled, its weights dropped in training.

    Dropping on the CPU, it attends with two products, a float32 softmax and
    :func:`~mmar.models.dropout.dropout`'s masks: torch's kernel takes its math path there with
    ATen's ``bernoulli_``, 7.2-9.6 against 6.5-7.3 ms a layer forward and backward at the
    released sizes and batch 64 (docs/speed.md). Without dropout, torch's kernel."""

    def __init__(self, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.qkv = nn.Linear(width, 3 * width)  # rows: query, key, value
        self.proj = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        batch, n, width = x.shape
        q, k, v = self.qkv(x).view(batch, n, 3, self.heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
        p = self.dropout if self.training else 0.0
        if p == 0.0 or x.device.type != "cpu":
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        else:  # torch's CPU kernels drop through the math kernel and ATen's slower mask
            scores = (q @ k.transpose(-1, -2)).float().mul_(q.shape[-1] ** -0.5)
            out = dropout(scores.softmax(dim=-1), p).to(v.dtype) @ v
        return self.proj(out.transpose(1, 2).reshape(batch, n, width))


class Block(nn.Module):
    def __init__(self, width: int, heads: int, ffn_ratio: int, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, ffn_ratio * width), nn.GELU(), nn.Linear(ffn_ratio * width, width)
        )
        self.drop = Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.drop(self.attn(self.norm1(x)))
        return x + self.drop(self.mlp(self.norm2(x)))


class TransformerStack(nn.Module):
    """Linear in -> + sine positions -> pre-norm blocks -> LayerNorm -> bias-free Linear."""

    def __init__(
        self,
        in_dim: int,
        num_layers: int,
        config: StackConfig,
        embed_dropout: bool = False,
    ) -> None:
        super().__init__()
        width = config.width
        self.proj = nn.Linear(in_dim, width)
        self.embed_drop = Dropout(config.dropout) if embed_dropout else nn.Identity()
        self.register_buffer(
            "positions", sinusoidal_positions(config.window, width), persistent=False
        )
        self.blocks = nn.ModuleList(
            Block(width, config.heads, config.ffn_ratio, config.dropout) for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, width, bias=False)
        self._init_weights()

    @torch.no_grad()
    def _init_weights(self) -> None:
        for module in [*self.blocks.modules(), self.out]:
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=INIT_STD)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def forward(self, x: Tensor) -> Tensor:
        x = self.embed_drop(self.proj(x)) + self.positions
        for block in self.blocks:
            x = block(x)
        return self.out(self.norm(x))


class TorchTransformerStack(nn.Module):
    """SAGE's stacks, as SAGE's networks have always been built here: the same layout (Linear in
    + sine positions -> pre-norm GELU layers -> LayerNorm -> bias-free Linear) on
    ``nn.TransformerEncoderLayer``, with torch's dropout (the FFN hidden layer too) and init
    (every layer a copy of the first). Kept apart so that matching the MotionMAR release leaves
    SAGE's training as it was."""

    def __init__(self, in_dim: int, num_layers: int, config: StackConfig) -> None:
        super().__init__()
        width = config.width
        self.proj = nn.Linear(in_dim, width)
        self.register_buffer(
            "positions", sinusoidal_positions(config.window, width), persistent=False
        )
        layer = nn.TransformerEncoderLayer(
            width, config.heads, config.ffn_ratio * width, config.dropout, activation="gelu",
            batch_first=True, norm_first=True,
        )  # fmt: skip
        self.layers = nn.TransformerEncoder(
            layer, num_layers, norm=nn.LayerNorm(width), enable_nested_tensor=False
        )
        self.out = nn.Linear(width, width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.layers(self.proj(x) + self.positions))
