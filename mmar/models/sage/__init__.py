"""SAGE ("Stratified Avatar Generation from Sparse Observations", CVPR 2024) as plain modules:
part VQ-VAEs (:mod:`.vqvae`), latent denoisers (:mod:`.diffusion`), the full-body decoder and the
online predictor (:mod:`.decoder`)."""
