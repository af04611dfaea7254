# @package _global_
# MotionMAR at quickstart sizes (experiment=quickstart): the whole pipeline on the embedded
# synthetic set with tiny models, on 2 CPU cores in minutes. Changed from the release for that
# budget: model sizes, epochs, windows per epoch, batch sizes, learning rates (raised for the tiny
# sizes), and no dropout in the tokenizer (drawing dropout masks is a quarter of a CPU step at this
# size, and the data are noise-free).
tokenizer:
  model:
    width: 128
    heads: 4
    enc_layers: 2
    dec_layers: 2
    dropout: 0.0
    code_dim: 32
    codebook_size: 256
  optim:
    lr: 1.0e-3
  schedule:
    milestones: [8, 11]
  fit:
    epochs: 12
    batch_size: 128
    windows_per_sequence: 100
    val_every: 4
generator:
  model:
    depth: 4
    width: 128
    heads: 4
  optim:
    lr: 1.0e-3
  schedule:
    warmup_epochs: 1
  fit:
    epochs: 15
    batch_size: 128
    windows_per_sequence: 100
    val_every: 5
    val_sequences: 2
refiner:
  model:
    hidden: 128
  optim:
    lr: 1.0e-3
  schedule:
    milestones: [8]
  clip_frames: 200
  fit:
    epochs: 10
    val_every: 5
