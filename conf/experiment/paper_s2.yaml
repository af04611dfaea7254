# @package _global_
# S2 at the published sizes: the S1 split with four trackers (pelvis added). The release changes
# the tokenizer's learning rate (2e-4) and epochs (100), decodes with tau 1.0 and weighs the MRN
# losses differently (DESIGN.md §7). The tokenizer milestones for 100 epochs are not published:
# [30, 50] is kept (our interpretation).
defaults:
  - paper_s1
  - override /data: amass_s2
  - _self_
meta:
  experiment: paper_s2
tokenizer:
  optim:
    lr: 2.0e-4
  fit:
    epochs: 100
generator:
  decoding:
    tau: 1.0
refiner:
  loss:
    rec: 0.1
    rotation: 0.1
    velocity: 60.0
    velocity3: 20.0
    local_joints: 0.1
    jitter: 0.3
