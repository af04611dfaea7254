# @package _global_
# sweeps/multimodality: SAGE (its samples differ by their diffusion noise).
defaults:
  - override /model: sage
  - override /ablation: none
