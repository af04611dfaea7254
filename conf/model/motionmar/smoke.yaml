# @package _global_
# MotionMAR at test sizes (experiment=smoke): the quickstart's with smaller models and fewer steps.
defaults:
  - quickstart
tokenizer:
  model:
    width: 64
    heads: 2
    enc_layers: 1
    dec_layers: 1
    code_dim: 16
    codebook_size: 64
  optim:
    lr: 2.0e-3
  schedule:
    milestones: [15]
  fit:
    epochs: 20
    batch_size: 64
    windows_per_sequence: 20
    val_every: 20
generator:
  model:
    depth: 2
    width: 64
    heads: 2
  optim:
    lr: 2.0e-3
  fit:
    epochs: 15
    batch_size: 64
    windows_per_sequence: 20
    val_every: 15
    val_sequences: 1
refiner:
  model:
    hidden: 64
  clip_frames: 100
  fit:
    epochs: 3
    val_every: 3
