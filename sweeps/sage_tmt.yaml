# "TMT helps SAGE": SAGE with its part VQ-VAEs, and with TMT part tokenizers, on S1. MotionMAR's row
# of this table comes from any MotionMAR record of the same setting (e.g. sweeps/main_s1).
#   python train.py -m -cd sweeps -cn sage_tmt
defaults:
  - train
  - override experiment: paper_s1
  - override model: sage
  - _self_
meta:
  sweep: sage_tmt
hydra:
  sweeper:
    params:
      ablation: none,sage_tmt
