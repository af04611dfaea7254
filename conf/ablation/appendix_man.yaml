# @package _global_
# MotionMAR with the MAN size the appendix states (conf/model/motionmar_appendix), as an ablation so
# that one sweep (sweeps/appendix) runs it beside the other appendix variants.
defaults:
  - override /model: motionmar_appendix
meta:
  ablation: appendix_man
