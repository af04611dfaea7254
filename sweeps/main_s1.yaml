# Main comparison on AMASS S1 (paper Table 1): MotionMAR and SAGE at the published sizes.
#   python train.py -m -cd sweeps -cn main_s1
# The other methods of the table are the paper's numbers (results/paper), printed beside ours.
defaults:
  - train
  - override experiment: paper_s1
  - _self_
meta:
  sweep: main_s1
hydra:
  sweeper:
    params:
      model: motionmar,sage
