# @package _global_
# SAGE's sections (their defaults: the dataclasses of mmar/stages/sage/*.py; the test settings:
# mmar/families/sage.py) and what in them follows the data or another section.
defaults:
  - /schema@sage_vqvae: sage_vqvae
  - /schema@sage_diffusion: sage_diffusion
  - /schema@sage_decoder: sage_decoder
  - /schema@sage_refiner: sage_refiner
  - /schema@eval: sage_eval
  - _self_
family: sage
stages: [sage_vqvae, sage_upper, sage_lower, sage_decoder, sage_refiner]
sage_vqvae:
  model:
    tracker_joints: ${len:${data.tracked_joints}}
    tracker_dim: ${data.tracker_dim}
    window: ${data.window}
sage_diffusion:         # both denoisers (stages sage_upper, sage_lower)
  model:
    latent_dim: ${sage_vqvae.model.code_dim}
    tracker_joints: ${sage_vqvae.model.tracker_joints}
    tracker_dim: ${sage_vqvae.model.tracker_dim}
    window: ${sage_vqvae.model.window}
  sample_steps: ${eval.sample_steps}
sage_decoder:
  model:
    latent_dim: ${sage_vqvae.model.code_dim}
    tracker_joints: ${sage_vqvae.model.tracker_joints}
    tracker_dim: ${sage_vqvae.model.tracker_dim}
    window: ${sage_vqvae.model.window}
  sample_steps: ${eval.sample_steps}
sage_refiner:
  sample_steps: ${eval.sample_steps}
  seed: ${seed}
  noise: ${eval.noise}     # the test predictor's noise, so that it refines what it gets
