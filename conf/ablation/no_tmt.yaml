# @package _global_
# w/o TMT (paper, module ablation). The paper gives no further detail; our interpretation: a single
# full-resolution tokenisation (one scale of 20 tokens, the same codebook and encoder/decoder) and
# MAN as a next-token model over those 20 tokens (token-causal mask, start token at position 0).
meta:
  ablation: no_tmt
tokenizer:
  model:
    scales: [20]
generator:
  model:
    mask: token
