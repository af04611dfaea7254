# Multimodality (not in the paper; docs/multimodality.md): 8 reconstructions of every test sequence
# per model, their mean and best-of-8 errors, how far apart they are (APD) and how often their
# tokens differ: MotionMAR sampled at tau 1 (its own distribution), 2.75 (the release's soft
# decoding temperature) and 8 (hot), w/o TMT, the continuous AE (nothing to sample) and SAGE (fresh
# diffusion noise per sample). The published metrics of each record stay the test decoding's; the
# draws feed the multimodality table alone. One job per `method` (sweeps/method/: SAGE takes none
# of MotionMAR's ablations, so the jobs are named methods, not a product of model and ablation).
# On S1 at paper sizes:
#   python train.py -m -cd sweeps -cn multimodality
# On the embedded set at quickstart sizes:
#   python train.py -m -cd sweeps -cn multimodality experiment=quickstart
# The stages are those of sweeps/ablation, sweeps/appendix and sweeps/main_s1: run after them,
# these jobs only evaluate.
defaults:
  - train
  - method: motionmar
  - override experiment: paper_s1
  - _self_
meta:
  sweep: multimodality
eval:
  samples: 8
  sampling:
    taus: [1.0, 2.75, 8.0]
hydra:
  sweeper:
    params:
      method: motionmar,no_tmt,continuous_ae,sage
