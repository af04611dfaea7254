# @package _global_
# S3 at the published sizes: 14 AMASS subsets (11753 / 1307), three trackers. What the release
# changes for MotionMAR: conf/model/motionmar/paper_s3.yaml.
defaults:
  - paper_s2
  - override /data: amass_s3
  - _self_
meta:
  experiment: paper_s3
