# @package _global_
# MotionMAR as released (the numbers of the paper were produced with these): TMT VQ-VAE with a
# 1024 x 64 codebook over scales (5, 10, 20); MAN depth 8, width 512, 8 heads; MRN BiGRU 2 x 256.
family: motionmar
meta:
  model: motionmar
tokenizer:
  model:
    width: 512
    heads: 4
    enc_layers: 4
    dec_layers: 4
    dropout: 0.1
    ffn_ratio: 4
    code_dim: 64
    codebook_size: 1024
    scales: [5, 10, 20]
    distance: cosine            # match on L2-normalised vectors; the raw code vector is added
    resample: linear            # point sampling, align_corners=False
    beta: 1.0
    phi_share: 4
    phi_ratio: 0.5
    continuous: false
    restart_after: 0            # dead-code restart off, as released
    usage_decay: 0.99
    decoder_trackers: true      # the released decoder also sees the trackers
    num_joints: 22
    tracker_joints: ${len:${data.tracked_joints}}
    tracker_dim: ${data.tracker_dim}   # 18; 19 for device sources (the validity mask appended)
    window: ${data.window}
generator:
  model:
    depth: 8
    width: 512
    heads: 8
    mlp_ratio: 4.0
    cond_dropout: 0.1
    adaln_gamma: 1.0e-3         # the release's alng
    adaln_scale: 0.5
    head_scale: 0.02
    drop_path: null             # null: 0.1 * depth / 24 (VAR)
    sac: latent                 # latent | none (no_sac) | raw (raw_multiscale)
    mask: block                 # block-causal over scales; token: next-token (no_tmt)
    continuous: ${tokenizer.model.continuous}
    vocab_size: ${tokenizer.model.codebook_size}
    code_dim: ${tokenizer.model.code_dim}
    scales: ${tokenizer.model.scales}
    tracker_joints: ${len:${data.tracked_joints}}
    tracker_dim: ${tokenizer.model.tracker_dim}
refiner:
  model:
    hidden: 512                 # total: 256 per direction when bidirectional
    layers: 2
    bidirectional: true
    dropout: 0.1
    num_joints: 22
  loss:                         # the S1 release weights (S2/S3 in conf/experiment/paper_s2, paper_s3)
    rec: 0.14
    rotation: 0.14
    rotation_distance: wrap     # wrap: MotionMAR axis-angle wrap L1; geodesic: SO(3) angle
    velocity_distance: smooth_l1
    velocity: 48.0
    velocity3: 16.0
    local_joints: 0.14
    hands: 0.1
    jitter: 0.24
