# @package _global_
# Test sizes (about a minute on 2 CPU cores): the quickstart's data and stages with smaller models
# and fewer steps. Good enough to beat the mean pose on MPJPE, MPJRE and Hand PE; not a benchmark.
# Tests that only check plumbing shrink it further with overrides (tests/conftest.py, TINY).
defaults:
  - quickstart
meta:
  experiment: smoke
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
progress: false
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
    milestones: [6]
  stats_batches: 5
  fit:
    epochs: 8
    batch_size: 64
    windows_per_sequence: 20
    val_every: 8
sage_upper:
  model:
    width: 32
    depth: 2
    heads: 2
  optim:
    lr: 2.0e-3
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
    milestones: [6]
  val_sequences: 1
  fit:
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
