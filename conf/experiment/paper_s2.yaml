# @package _global_
# S2 at the published sizes: the S1 split with four trackers (pelvis added). What the release
# changes for MotionMAR: conf/model/motionmar/paper_s2.yaml.
defaults:
  - paper_s1
  - override /data: amass_s2
  - _self_
meta:
  experiment: paper_s2
