# @package _global_
# The default: the whole pipeline on the embedded synthetic set with tiny models, on 2 CPU cores in
# minutes. Changed from the release for that budget: model sizes, epochs, windows per epoch, batch
# sizes, learning rates (raised for the tiny sizes), and no dropout in the tokenizer (drawing dropout
# masks is a quarter of a CPU step at this size, and the data are noise-free).
meta:
  experiment: quickstart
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
    milestones: [8]
  clip_frames: 200
  fit:
    epochs: 10
    val_every: 5
# SAGE (model=sage): its five stages in about the same budget (sage_lower follows sage_upper). The
# online protocol runs 2 x 5 denoiser passes per frame (for the refiner's inputs and the test), so
# the denoisers are narrower than MAN, and the decoder, which samples its latents, trains shorter.
sage_vqvae:
  model:
    width: 64
    heads: 4
    enc_layers: 2
    dec_layers: 2
    dropout: 0.0
    code_dim: 32
    codebook_size: 256
    restart_after: 20
  optim:
    lr: 1.0e-3
    milestones: [8, 11]
  stats_batches: 20
  fit:
    epochs: 12
    batch_size: 128
    windows_per_sequence: 100
    val_every: 4
sage_upper:
  model:
    width: 64
    depth: 4
    heads: 4
  optim:
    lr: 1.0e-3
    milestones: [10]
  fit:
    epochs: 12
    batch_size: 128
    windows_per_sequence: 60
    val_sequences: 4
    val_every: 4
sage_decoder:
  model:
    width: 128
    heads: 4
    layers: 2
    dropout: 0.0
  optim:
    lr: 1.0e-3
    milestones: [6]
  val_sequences: 2
  fit:
    epochs: 8
    batch_size: 128
    windows_per_sequence: 60
    val_every: 4
sage_refiner:
  model:
    hidden: 128
  optim:
    lr: 1.0e-3
    milestones: [5]
  clip_frames: 200
  fit:
    epochs: 6
    val_every: 3
