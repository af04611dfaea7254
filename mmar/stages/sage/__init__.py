"""The SAGE stages, in training order (``conf/model/sage.yaml``):

1. ``sage_vqvae`` (:mod:`mmar.stages.sage.vqvae`): both part tokenizers, then their latent
   statistics;
2. ``sage_upper`` / ``sage_lower`` (:mod:`mmar.stages.sage.diffusion`): the latent denoisers, the
   lower one conditioned on the ground-truth upper latent;
3. ``sage_decoder`` (:mod:`mmar.stages.sage.decoder`): the full-body decoder on the latents the
   frozen denoisers sample;
4. ``sage_refiner`` (:mod:`mmar.stages.sage.refiner`): the unidirectional GRU on the whole SAGE
   predictor's online output.
"""
