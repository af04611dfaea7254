# @package _global_
# Appendix: SAC resamples the raw tracker signals to each scale length (then embeds them) instead of
# linearly interpolating its latent convolutional features.
meta:
  ablation: raw_multiscale
generator:
  model:
    sac: raw
