# @package _global_
# S1 at the published sizes (docs/model.md; the values of conf/train.yaml and conf/model/motionmar
# are the release's S1 setting): AMASS S1, head + wrist trackers, one GPU with mixed precision.
# Stage schedules: tokenizer 60 epochs x 500 windows per sequence, MAN 500 x 1000, MRN 200 epochs.
defaults:
  - override /data: amass_s1
  - override /trainer: gpu
meta:
  experiment: paper_s1
data:
  num_workers: 8
  # The release validated on the test split and kept the last epoch; mmar holds out 10% of the
  # training split by default. data.val_on_test=true reproduces the release exactly.
