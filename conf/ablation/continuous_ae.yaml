# @package _global_
# Appendix: a continuous autoencoder in place of the VQ-VAE. Same encoder/decoder and multi-scale
# residual structure without quantisation; MAN regresses the per-scale continuous latents.
meta:
  ablation: continuous_ae
tokenizer:
  model:
    continuous: true
