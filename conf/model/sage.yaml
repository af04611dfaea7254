# @package _global_
# SAGE ("Stratified Avatar Generation from Sparse Observations", CVPR 2024) at its published sizes:
# upper- and lower-body VQ-VAEs over 20-frame windows (Transformer 4 + 4 layers, width 256, a
# 512 x 384 codebook, the encoder also sees the trackers); an upper-body latent denoiser on the
# trackers, then a lower-body one on the trackers and the upper latent (DiT-style AdaLN, 12
# layers; cosine schedule, 1000 training steps, x0-prediction, DDIM in 5 steps); a full-body
# Transformer decoder fusing both latents with the trackers; a unidirectional 2-layer GRU refiner
# (hidden 512), residual. 136.47 M parameters in all (the paper's efficiency table: 137.35 M).
#
# The latent the diffusion runs on: each part VQ-VAE's quantised code vectors z_q [B, 20, 384], one
# per frame, standardised per channel by their mean and std over training windows (measured by
# the sage_vqvae stage once trained). Not given by the paper, chosen here: the denoiser width
# (512, 8 heads) and its per-frame AdaLN condition, the decoder's size (that of a VQ-VAE decoder),
# the losses, dead-code restart, learning rates and epochs, and that the decoder trains on
# latents the frozen denoisers sample (sage_decoder.latents).
family: sage
meta:
  model: sage
stages: [sage_vqvae, sage_upper, sage_lower, sage_decoder, sage_refiner]

sage_vqvae:
  _target_: mmar.stages.sage_vqvae.SageVQVAEStage
  model:
    tokenizer: vqvae            # vqvae (SAGE) | tmt (conf/ablation/sage_tmt)
    width: 256
    heads: 4
    enc_layers: 4
    dec_layers: 4
    ffn_ratio: 4
    dropout: 0.1
    code_dim: 384
    codebook_size: 512
    beta: 0.25                  # commitment weight
    restart_after: 100          # a code unused for this many steps moves onto an encoder output
    scales: [5, 10, 20]         # the TMT's only; a VQ-VAE has one scale, the window
    tracker_joints: ${len:${data.tracked_joints}}
    tracker_dim: ${data.tracker_dim}
    window: ${data.window}
  loss:                         # per part, summed over both parts (the TMT stage's weights)
    rec: 1.0
    velocity: 10.0
    local_joints: 5.0
    hands: 5.0                  # the upper body's wrists
    vq: 1.0
  optim:
    lr: 2.0e-4
    weight_decay: 1.0e-4
    betas: [0.9, 0.99]
    milestones: [60, 80]
    gamma: 0.1
  stats_batches: 100            # training batches the latent statistics are measured on
  fit:
    epochs: 100
    batch_size: 512
    windows_per_sequence: 500
    val_sequences: null
    val_every: 10

sage_upper:
  _target_: mmar.stages.sage_diffusion.SageDiffusionStage
  part: upper
  model:
    width: 512
    depth: 12
    heads: 8
    mlp_ratio: 4.0
    dropout: 0.0
    train_steps: 1000           # cosine schedule
  loss: {}                      # the x0-prediction MSE; no options
  optim:
    lr: 1.0e-4
    weight_decay: 0.0
    betas: [0.9, 0.999]
    milestones: [150]
    gamma: 0.1
  sample_steps: 5               # DDIM, eta 0 (validation, decoder inputs, test)
  fit:
    epochs: 200
    batch_size: 512
    windows_per_sequence: 500
    val_sequences: 8
    val_every: 10

sage_lower:
  _target_: mmar.stages.sage_diffusion.SageDiffusionStage
  part: lower                   # conditioned on the trackers and the upper latent
  model: ${sage_upper.model}
  loss: {}
  optim: ${sage_upper.optim}
  sample_steps: ${sage_upper.sample_steps}
  fit: ${sage_upper.fit}

sage_decoder:
  _target_: mmar.stages.sage_decoder.SageDecoderStage
  model:
    width: 256
    heads: 4
    layers: 4
    ffn_ratio: 4
    dropout: 0.1
  loss:                         # equal weights: the TMT stage's (velocity 10, joints 5, hands 5)
    rec: 1.0                    # cost the decoder rotation accuracy on sampled latents
    root_weight: 1.0
    velocity: 1.0
    local_joints: 1.0
    hands: 1.0
  optim:
    lr: 2.0e-4
    weight_decay: 1.0e-4
    betas: [0.9, 0.999]
    milestones: [60, 80]
    gamma: 0.1
  latents: sampled              # sampled: by the frozen denoisers, as at inference | encoded
  sample_steps: ${sage_upper.sample_steps}
  val_sequences: 4              # validation runs the whole predictor on this many sequences
  fit:
    epochs: 100
    batch_size: 512
    windows_per_sequence: 500
    val_sequences: ${..val_sequences}
    val_every: 10

sage_refiner:
  _target_: mmar.stages.sage_refiner.SageRefinerStage
  model:
    hidden: 512
    layers: 2
    bidirectional: false        # SAGE's refiner is unidirectional
    dropout: 0.1
    num_joints: 22
  loss:                         # the platform's MRN loss (MotionMAR's S1 release weights)
    rec: 0.14
    rotation: 0.14
    rotation_distance: wrap
    velocity_distance: smooth_l1
    velocity: 48.0
    velocity3: 16.0
    local_joints: 0.14
    hands: 0.1
    jitter: 0.24
  optim:
    lr: 1.0e-4
    weight_decay: 1.0e-4
    betas: [0.9, 0.999]
    milestones: [15]
    gamma: 0.2
  sample_steps: ${sage_upper.sample_steps}
  seed: ${seed}                 # the noise of the cached predictions it trains on
  # How the online predictor draws each window's initial noise, for the refiner's inputs and the
  # test (here so that the two agree). fresh: each window from its own noise, a literal per-window
  # sampler (consecutive output frames are independent samples); shared: every window from the
  # same noise, a deterministic map from trackers to pose. The paper does not say; at quickstart
  # sizes shared cut Jitter 5485 -> 40 m/s^3 (GT 33) and MPJVE 55.6 -> 17.4 at equal MPJPE.
  noise: fresh
  clip_frames: 500
  fit:
    epochs: 50
    batch_size: 1
    val_sequences: null
    val_every: 10
