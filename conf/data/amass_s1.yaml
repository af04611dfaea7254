# S1 — AvatarPoser protocol 1 (AGRoL, SAGE, MotionMAR S1): CMU, BioMotionLab_NTroje, MPI_HDM05,
# 4814 train / 536 test sequences; head and both wrists tracked.
# `protocol: S1-motionmar` uses MotionMAR's own BML train list (4813: rub086/0010_normal_jog2 absent).
defaults:
  - synthetic
  - _self_
name: amass_s1
source: amass
protocol: S1
amass_root: ${oc.env:MMAR_AMASS_ROOT,null}   # the unpacked AMASS "SMPL+H G" folder
split_dir: ${oc.env:MMAR_SPLIT_DIR,null}     # folder holding S1/ and S3/ split lists
synthetic: null
num_workers: 4
