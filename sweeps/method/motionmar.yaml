# @package _global_
# sweeps/multimodality: MotionMAR as released.
defaults:
  - override /ablation: none
