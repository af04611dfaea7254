# The appendix variants on S1: causal GRU refiner, continuous autoencoder, geodesic rotation loss,
# raw multi-scale control, and the MAN size the appendix states (ablation appendix_man).
#   python train.py -m -cd sweeps -cn appendix
defaults:
  - train
  - override experiment: paper_s1
  - _self_
meta:
  sweep: appendix
hydra:
  sweeper:
    params:
      ablation: causal_gru,continuous_ae,geodesic_loss,raw_multiscale,appendix_man
