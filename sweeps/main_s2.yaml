# Main comparison on AMASS S2 (four trackers, the pelvis added): MotionMAR and SAGE.
#   python train.py -m -cd sweeps -cn main_s2
defaults:
  - train
  - override experiment: paper_s2
  - _self_
meta:
  sweep: main_s2
hydra:
  sweeper:
    params:
      model: motionmar,sage
