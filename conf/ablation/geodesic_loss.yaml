# @package _global_
# Appendix: the MRN rotation loss as the SO(3) geodesic distance instead of the wrapped axis-angle L1.
meta:
  ablation: geodesic_loss
refiner:
  loss:
    rotation_distance: geodesic
