# The temporal-scales table (2 / 3 / 4 scales) on S1. The generator and refiner of each job follow
# its tokenizer's scales (content-addressed stages: nothing is shared across scale counts).
#   python train.py -m -cd sweeps -cn scales
defaults:
  - train
  - override experiment: paper_s1
  - _self_
meta:
  sweep: scales
hydra:
  sweeper:
    params:
      ablation: two_scales,none,four_scales
