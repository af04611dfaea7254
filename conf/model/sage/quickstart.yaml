# @package _global_
# SAGE at quickstart sizes (experiment=quickstart): its five stages in about MotionMAR's budget
# (both denoisers share sage_diffusion). The online protocol runs 2 x 5 denoiser passes per frame (for the
# refiner's inputs and the test), so the denoisers are narrower than MAN, and the decoder, which
# samples its latents, trains shorter.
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
  schedule:
    milestones: [8, 11]
  stats_batches: 20
  fit:
    epochs: 12
    batch_size: 128
    windows_per_sequence: 100
    val_every: 4
sage_diffusion:
  model:
    width: 64
    depth: 4
    heads: 4
  optim:
    lr: 1.0e-3
  schedule:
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
  schedule:
    milestones: [6]
  fit:
    val_sequences: 2
    epochs: 8
    batch_size: 128
    windows_per_sequence: 60
    val_every: 4
sage_refiner:
  model:
    hidden: 128
  optim:
    lr: 1.0e-3
  schedule:
    milestones: [5]
  clip_frames: 200
  fit:
    epochs: 6
    val_every: 3
