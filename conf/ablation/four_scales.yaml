# @package _global_
# Scales table: four temporal scales (2, 5, 10, 20) instead of (5, 10, 20).
meta:
  ablation: four_scales
tokenizer:
  model:
    scales: [2, 5, 10, 20]
