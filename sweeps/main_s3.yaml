# Main comparison on AMASS S3 (the 14-subset random 90/10 split): MotionMAR and SAGE, three seeds
# (the split is random; `mmar tables` prints mean +- std over seeds).
#   python train.py -m -cd sweeps -cn main_s3
defaults:
  - train
  - override experiment: paper_s3
  - _self_
meta:
  sweep: main_s3
hydra:
  sweeper:
    params:
      model: motionmar,sage
      seed: 0,1,2
