# gorp_sim on the CMU BVH clips (data=cmu's import, split and validation): the device-conditions
# counterpart of data=cmu. data.base.bvh_dir=../shared/mocap/cmu (or $MMAR_BVH_DIR).
defaults:
  - gorp_sim
  - cmu@base
  - _self_
name: gorp_sim_cmu
val_fraction: ${.base.val_fraction}
val_on_test: ${.base.val_on_test}
