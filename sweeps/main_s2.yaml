# Main comparison on AMASS S2 (four trackers, the pelvis added): MotionMAR and SAGE.
#   python train.py -m -cd sweeps -cn main_s2
defaults:
  - train
  - override experiment: paper_s2
  - _self_
data:
  tracked_joints: [0, 15, 20, 21]   # paper_s2's; kept here so that experiment=quickstart is S2-like
meta:
  sweep: main_s2
hydra:
  sweeper:
    params:
      model: motionmar,sage
