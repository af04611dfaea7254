# Real VR device conditions (GORP): MotionMAR and SAGE at the S1 sizes on device-tracked input.
#   MMAR_GORP_DIR=/path/to/gorp python train.py -m -cd sweeps -cn gorp
# Without the recordings, the same comparison under simulated device conditions on the embedded set:
#   python train.py -m -cd sweeps -cn gorp experiment=quickstart data=gorp_sim
defaults:
  - train
  - override experiment: paper_s1
  - override data: gorp
  - _self_
meta:
  sweep: gorp
hydra:
  sweeper:
    params:
      model: motionmar,sage
