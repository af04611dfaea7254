# @package _global_
# w/o SAC (paper, module ablation): "the same conditioning vector at every scale" — no per-scale
# aligned control features are added to the tokens; AdaLN is driven by the start token plus the
# trackers' encoder features pooled over the window.
meta:
  ablation: no_sac
generator:
  model:
    sac: none
