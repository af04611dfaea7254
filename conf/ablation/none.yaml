# @package _global_
# The full model.
meta:
  ablation: none
