"""What ``mmar bench`` counts: FLOPs of matrix products and of attention, on the CPU too."""

from __future__ import annotations

import torch

from mmar.bench.generator import flops
from mmar.models.transformer import SelfAttention


def test_flops_count_attention_on_the_cpu():
    width, frames = 64, 20
    attention = SelfAttention(width, heads=4, dropout=0.0).eval()
    linears = 2 * frames * width * 3 * width + 2 * frames * width * width  # qkv, output
    scores_and_mix = 2 * 2 * frames * frames * width  # q k^T and p v, over all heads
    with torch.no_grad():
        assert flops(attention, torch.randn(1, frames, width)) == linears + scores_and_mix
