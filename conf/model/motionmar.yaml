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
generator:
  optim:
    # The release's MAN learning rate: 1e-4 per 256 windows of the global batch (2e-4 at 512).
    # fit.batch_size is the global batch whatever the number of processes, so the same config
    # trains with the same learning rate on 1 or 8 GPUs; a smaller batch scales it down.
    lr: ${per256:1.0e-4,${generator.fit.batch_size}}
