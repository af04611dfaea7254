# @package _global_
# MotionMAR(Spatial) (paper appendix): the token hierarchy runs over body parts instead of time —
# root {0} -> torso {3, 6, 9, 12, 15} -> limbs (the 14 other joints) -> hands {20, 21}, every level
# at the full 20-frame window (mmar/models/spatial.py). The paper gives only the order of the parts;
# our choices:
# - level k's target: the (shared, temporal) encoder on the motion with the joints of finer levels
#   replaced by a learned placeholder (the rest pose at init), so it sees the joints of levels <= k
#   only; the last level's target is the temporal tokenizer's latent;
# - level k's 20 tokens quantise that target minus the coarser levels' f_hat, with the one codebook
#   of the temporal tokenizer shared by the levels and a phi conv per level; VQ loss per level on
#   the cumulative f_hat;
# - the decoder (with the trackers, as released) reconstructs all 22 joints from the last level's
#   f_hat; each coarser level's f_hat is also decoded and scored (6D SmoothL1) on its own joints
#   (loss.levels), which keeps a coarse level's tokens from collapsing onto a constant code;
# - MAN unchanged: scales [20, 20, 20, 20] (generator.model.scales interpolates them), block-causal
#   over the 4 levels (80 positions: level 1 the start token, level k+1 the f_hat of levels <= k);
# - SAC unchanged: every level gets the same 20-frame latent features (so sac: raw would be the
#   same), told apart by MAN's level embedding.
meta:
  ablation: spatial
tokenizer:
  model:
    hierarchy: spatial
    levels: [root, torso, limbs, hands]   # mmar.models.spatial.LEVEL_GROUPS names, or joint lists
    scales: [20, 20, 20, 20]              # one full window per level
  loss:
    levels: 1.0
