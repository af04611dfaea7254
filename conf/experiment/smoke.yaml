# @package _global_
# Seconds-scale settings for tests and CI: the quickstart path with a smaller synthetic set, smaller
# models and a few epochs. Not a benchmark of quality.
defaults:
  - quickstart
meta:
  experiment: smoke
data:
  synthetic:
    subjects: 4
    takes_per_subject: 3
    seconds: [3.0, 4.0]
prepare:
  workers: 1
tokenizer:
  model:
    width: 32
    heads: 2
    enc_layers: 1
    dec_layers: 1
    code_dim: 16
    codebook_size: 64
  fit:
    epochs: 4
    batch_size: 128
    windows_per_sequence: 100
    val_every: 4
generator:
  model:
    depth: 2
    width: 32
    heads: 2
  fit:
    epochs: 4
    batch_size: 128
    windows_per_sequence: 100
    val_every: 4
  val_sequences: 1
refiner:
  model:
    hidden: 32
  clip_frames: 100
  fit:
    epochs: 2
    val_every: 2
progress: false
