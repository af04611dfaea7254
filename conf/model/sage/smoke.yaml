# @package _global_
# SAGE at test sizes (experiment=smoke): the quickstart's with smaller models and fewer steps.
defaults:
  - quickstart
sage_vqvae:
  model:
    width: 32
    heads: 2
    enc_layers: 1
    dec_layers: 1
    code_dim: 16
    codebook_size: 64
  optim:
    lr: 2.0e-3
  schedule:
    milestones: [6]
  stats_batches: 5
  fit:
    epochs: 8
    batch_size: 64
    windows_per_sequence: 20
    val_every: 8
sage_diffusion:
  model:
    width: 32
    depth: 2
    heads: 2
  optim:
    lr: 2.0e-3
  schedule:
    milestones: [8]
  fit:
    epochs: 8
    batch_size: 64
    windows_per_sequence: 20
    val_sequences: 1
    val_every: 8
sage_decoder:
  model:
    width: 32
    heads: 2
    layers: 1
  optim:
    lr: 2.0e-3
  schedule:
    milestones: [6]
  fit:
    val_sequences: 1
    epochs: 6
    batch_size: 64
    windows_per_sequence: 20
    val_every: 6
sage_refiner:
  model:
    hidden: 32
  clip_frames: 100
  fit:
    epochs: 2
    val_every: 2
