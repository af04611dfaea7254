# The efficiency table: parameters (from the records) and inference speed (`mmar bench generator`,
# results/bench) of MotionMAR and SAGE trained on S1. The jobs are main_s1's: run after it, they
# reuse its stages and only evaluate again.
#   python train.py -m -cd sweeps -cn efficiency && mmar bench generator
defaults:
  - train
  - override experiment: paper_s1
  - _self_
meta:
  sweep: efficiency
hydra:
  sweeper:
    params:
      model: motionmar,sage
