# @package _global_
# Train every stage of `stages`, or reuse it from the stage cache when its inputs are unchanged.
weights:
  source: trained
  setting: null
