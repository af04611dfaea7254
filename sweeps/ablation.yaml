# The module ablation table (paper: w/o MRN, w/o SAC, w/o TMT, MotionMAR) on S1 at paper sizes:
#   python train.py -m -cd sweeps -cn ablation
# On the embedded set at quickstart sizes (one override):
#   python train.py -m -cd sweeps -cn ablation experiment=quickstart
defaults:
  - train
  - override experiment: paper_s1
  - _self_
meta:
  sweep: ablation
hydra:
  sweeper:
    params:
      ablation: none,no_mrn,no_sac,no_tmt
