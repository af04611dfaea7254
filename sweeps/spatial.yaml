# Temporal vs spatial token hierarchy (paper appendix) on S1.
#   python train.py -m -cd sweeps -cn spatial
defaults:
  - train
  - override experiment: paper_s1
  - _self_
meta:
  sweep: spatial
hydra:
  sweeper:
    params:
      ablation: none,spatial
