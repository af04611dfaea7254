# @package _global_
# MotionMAR as released (the numbers of the paper were produced with these): TMT VQ-VAE with a
# 1024 x 64 codebook over scales (5, 10, 20); MAN depth 8, width 512, 8 heads; MRN BiGRU 2 x 256.
# The family's sections and wiring: conf/family/motionmar.yaml (every default is a dataclass).
# The experiment's sizes for this family: conf/model/motionmar/<experiment>.yaml.
defaults:
  - /family/motionmar@_global_
  - _self_
  - optional /model/motionmar@_global_: ${experiment}
meta:
  model: motionmar
