# @package _global_
# sweeps/multimodality: MotionMAR with ablation=continuous_ae.
defaults:
  - override /ablation: continuous_ae
