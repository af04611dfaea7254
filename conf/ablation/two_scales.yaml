# @package _global_
# Scales table: two temporal scales (T/2, T) = (10, 20) instead of (5, 10, 20).
meta:
  ablation: two_scales
tokenizer:
  model:
    scales: [10, 20]
