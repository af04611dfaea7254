# @package _global_
# What the paper's text and appendix state, where it differs from the release (recipe=release,
# the default, produced the published numbers). Applied after the experiment, before the ablation,
# so `ablation=geodesic_loss recipe=paper` still takes the ablation's rotation distance, while its
# learning rates replace an experiment's (the quickstart's raised ones too): meant for paper sizes.
# The paper's MAN size (width 1024, 16 heads) is a model of its own: model=motionmar_appendix.
meta:
  recipe: paper
tokenizer:
  loss:            # "1.0 reconstruction, 0.25 VQ, 5.0 local joints and hands": no velocity term,
    rec: 1.0       # the root not down-weighted (the release: velocity 10, root 0.2)
    root_weight: 1.0
    velocity: 0.0
    local_joints: 5.0
    hands: 5.0
    vq: 0.25
generator:
  optim:           # "AdamW, learning rate 1e-4, weight decay 1e-4" (the release: 2e-4, 0.05)
    lr: 1.0e-4
    weight_decay: 1.0e-4
refiner:
  optim:
    lr: 1.0e-4     # the release: 8e-5
  loss:            # only the terms the paper states, weight 1 each: the axis-angle wrap L1 and
    rec: 0.0       # the L1 velocity at strides 1 and 3
    rotation: 1.0
    rotation_distance: wrap
    velocity_distance: l1
    velocity: 1.0
    velocity3: 1.0
    local_joints: 0.0
    hands: 0.0
    jitter: 0.0
