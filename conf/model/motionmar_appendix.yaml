# @package _global_
# MotionMAR with the MAN the paper's appendix states: width 1024, 16 heads, 16 layers ("8/16-layer
# settings"; 16 taken here). The released code trained depth 8 / width 512 (conf/model/motionmar).
defaults:
  - /family/motionmar@_global_
  - _self_
  - optional /model/motionmar@_global_: ${experiment}   # the experiment's sizes still win
meta:
  model: motionmar_appendix
generator:
  model:
    depth: 16
    width: 1024
    heads: 16
