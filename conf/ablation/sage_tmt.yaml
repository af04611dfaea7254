# @package _global_
# SAGE(TMT) (paper, "TMT helps SAGE when inserted into its pipeline"): SAGE's stratified pipeline
# with both part VQ-VAEs replaced by MotionMAR's TMT multi-scale tokenizer over the part's joints
# (mmar.models.tokenizer.MotionTokenizer with num_joints 14 / 9): scales (5, 10, 20), one shared
# codebook per part, cosine matching, phi smoothing, the TMT's commitment weight (beta 1.0) and
# no dead-code restart; its encoder sees the part's motion only and its decoder also the
# trackers. Sizes stay SAGE's (width 256, 4 + 4 layers, a 512 x 384 codebook), so only the
# tokenisation changes.
#
# The latent the diffusion runs on: the TMT's cumulative f_hat [B, 20, 384] of each part (the sum
# over the three scales of the upsampled, phi-smoothed code vectors, i.e. what the TMT decoder
# decodes), standardised per channel like SAGE's z_q. The denoisers, the full-body decoder and
# the refiner are unchanged.
defaults:
  - override /model: sage
meta:
  ablation: sage_tmt
sage_vqvae:
  model:
    tokenizer: tmt
    scales: [5, 10, 20]
    beta: 1.0
    restart_after: 0            # the TMT's release: no dead-code restart
