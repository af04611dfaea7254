# @package _global_
# MotionMAR on S2 as released: the tokenizer's learning rate (2e-4) and epochs (100), decoding tau
# 1.0, and the MRN loss weights of S2/S3 (docs/model.md). The tokenizer milestones for 100 epochs
# are not published: [30, 50] is kept (our interpretation).
tokenizer:
  optim:
    lr: 2.0e-4
  fit:
    epochs: 100
eval:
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
