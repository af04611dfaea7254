# @package _global_
# Appendix: MRN with a unidirectional (causal) GRU, hidden 512, instead of the bidirectional one.
# Faster and streamable; the paper reports slightly worse quality and smoothness.
meta:
  ablation: causal_gru
refiner:
  model:
    bidirectional: false
