# @package _global_
# w/o MRN (paper, module ablation): no refinement stage; the decoded motion of the online protocol
# is scored as it is.
meta:
  ablation: no_mrn
stages: [tokenizer, generator]
