# @package _global_
# sweeps/multimodality: MotionMAR with ablation=no_tmt.
defaults:
  - override /ablation: no_tmt
