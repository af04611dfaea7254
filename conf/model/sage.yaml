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
#
# The family's sections and wiring: conf/family/sage.yaml (every default is a dataclass). The
# experiment's sizes for this family: conf/model/sage/<experiment>.yaml.
defaults:
  - /family/sage@_global_
  - _self_
  - optional /model/sage@_global_: ${experiment}
meta:
  model: sage
