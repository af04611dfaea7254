# The whole MotionMAR pipeline for one configuration: prepare -> tokenizer -> generator -> refiner ->
# online test evaluation -> one results record. Stage values below are the released S1 setting
# (DESIGN.md §7); `model`, `experiment` and `ablation` override them.
defaults:
  - _self_
  - data: synthetic
  - model: motionmar
  - trainer: cpu
  - logger: csv
  - experiment: quickstart
  - recipe: release     # release | paper: where the paper states other settings than the code
  - weights: trained    # trained | official: the release's weights (mmar import-official)
  - ablation: none

seed: 0
family: motionmar                         # which model family's stages and predictor (conf/model)
progress: true                            # progress bars (tests turn them off)
stages: [tokenizer, generator, refiner]   # the trained stages, in order (no_mrn drops the refiner)

meta:   # labels for records and tables; each group file sets its own
  model: motionmar
  experiment: null
  ablation: none
  recipe: release      # conf/recipe
  sweep: null          # sweep files set it; W&B groups a sweep's runs by it

paths:
  # One absolute cache shared by every job (prepared stores, trained stages); null means
  # $MMAR_CACHE_DIR, else $XDG_CACHE_HOME/mmar, else ~/.cache/mmar.
  cache_dir: null
  results_dir: null    # null: <repo>/results (records go to results_dir/runs)
  output_dir: ${hydra:runtime.output_dir}   # this job's logs (Hydra's per-job folder)

prepare:
  workers: 2

tokenizer:
  _target_: mmar.stages.tokenizer.TokenizerStage
  model: ???           # conf/model
  loss:                # the release's weights; the paper's 1.0 / 0.25 / 5 / 5: recipe=paper
    rec: 1.0
    root_weight: 0.2
    velocity: 10.0
    local_joints: 5.0
    hands: 5.0
    vq: 0.25
  optim:
    lr: 1.0e-4
    weight_decay: 1.0e-4
    betas: [0.9, 0.99]
    milestones: [30, 50]
    gamma: 0.25
  fit:
    epochs: 60
    batch_size: 512
    windows_per_sequence: 500   # an "epoch" = this many random windows per training sequence
    val_sequences: null         # null: every validation sequence
    val_every: 1                # validate every n epochs
    log_every: 10               # log training metrics every n steps
    checkpoint_every_steps: null   # null: checkpoint (for resuming) at every epoch's end
    precision: 32-true          # the release trains the VQ-VAE in fp32 whatever the trainer (null: the trainer's)

generator:
  _target_: mmar.stages.generator.GeneratorStage
  model: ???
  loss:
    scale_weighting: positions  # CE averaged over all 35 positions (scales weigh 5:10:20), as released
  optim:
    lr: 2.0e-4                  # 1e-4 x 512 / 256
    weight_decay: 0.05
    betas: [0.9, 0.95]
    warmup_epochs: 10
    warmup_start: 0.005
    hold_fraction: 0.05
    final_factor: 0.1
  decoding:                     # also the test decoding; S1 release: soft, tau 2.75 (S2/S3: 1.0)
    mode: soft
    tau: 2.75
    top_k: 0
    top_p: 1.0
    guidance: 1.0
  val_sequences: 4              # validation generates motion for this many sequences (online)
  fit:
    epochs: 500
    batch_size: 512
    windows_per_sequence: 1000
    grad_clip: 2.0
    val_sequences: ${..val_sequences}
    val_every: 10
    log_every: 10
    checkpoint_every_steps: 2000   # an S1 epoch is ~9400 steps

refiner:
  _target_: mmar.stages.refiner.RefinerStage
  model: ???
  loss: ???                     # conf/model: the S1 release weights
  optim:
    lr: 8.0e-5                  # the paper says 1e-4
    weight_decay: 1.0e-4
    betas: [0.9, 0.999]
    milestones: [15]
    gamma: 0.2
  decoding: ${generator.decoding}
  clip_frames: 500
  fit:
    epochs: 200
    batch_size: 1
    val_sequences: null
    val_every: 10
    log_every: 50
    checkpoint_every_steps: null

eval:
  protocol: online              # online (MotionMAR, SAGE) | offline (AGRoL)
  device: auto                  # auto: the GPU when the trainer uses one, else cpu | cpu | cuda
  batch_windows: 1024
  gt_rotations: raw             # raw: the stored axis-angle (published); targets: from the 6D targets
  max_sequences: null
