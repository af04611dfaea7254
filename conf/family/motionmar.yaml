# @package _global_
# MotionMAR's sections (their defaults: the dataclasses of mmar/stages/{tokenizer,generator,refiner}.py;
# the test settings: mmar/families/motionmar.py) and what in them follows the data or another section.
defaults:
  - /schema@tokenizer: tokenizer
  - /schema@generator: generator
  - /schema@refiner: refiner
  - /schema@eval: motionmar_eval
  - _self_
family: motionmar
stages: [tokenizer, generator, refiner]   # the trained stages, in order (no_mrn drops the refiner)
tokenizer:
  model:
    tracker_joints: ${len:${data.tracked_joints}}
    tracker_dim: ${data.tracker_dim}   # 18; 19 for device sources (the validity mask appended)
    window: ${data.window}
generator:
  model:   # MAN predicts the tokenizer's tokens
    continuous: ${tokenizer.model.continuous}
    codebook_size: ${tokenizer.model.codebook_size}
    code_dim: ${tokenizer.model.code_dim}
    scales: ${tokenizer.model.scales}
    tracker_joints: ${tokenizer.model.tracker_joints}
    tracker_dim: ${tokenizer.model.tracker_dim}
  decoding: ${eval.decoding}
refiner:
  decoding: ${eval.decoding}
