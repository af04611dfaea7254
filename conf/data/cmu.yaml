# cmu — real CMU motion capture (BVH, e.g. ../shared/mocap/cmu) retargeted onto the 22-joint SMPL
# skeleton by mmar.data.bvh, imported once into the cache at the files' rate (120 Hz; preparation
# strides to 60 fps as for AMASS) and split by clip: a hash of the clip name puts test_fraction of
# the clips (at least one) in test, or test_clips lists them. Head and both wrists tracked, as S1.
# Not an AMASS protocol: these are not AMASS's CMU fits (MoSh bodies), so numbers are not
# comparable with the paper's. The 7 shared clips (1-4 s each) give train 09_01 111_10 111_37
# 75_10 93_03, test 115_06 16_27.
defaults:
  - synthetic
  - _self_
name: cmu
source: cmu
protocol: cmu
bvh_dir: ${oc.env:MMAR_BVH_DIR,null}   # searched recursively; clip name = file stem
joint_map: null                        # '<bvh_joint> <smpl_joint>' file; null = CMU's skeleton
bvh_scale: 0.056444                    # metres per BVH unit (CMU's MotionBuilder conversion)
bvh_fps: null                          # import rate (60 or 120); null = the file's own
bvh_calibration: 0                     # frame standing for SMPL's rest pose (CMU: the T-pose);
                                       # null = the hierarchy's zero pose, every frame kept
# Each clip is shifted so that its lowest foot joint is at z = 0. SMPL's legs are not the
# subject's, so with the pelvis on the subject's hips the feet would float or sink by subject:
# lowest foot joint -0.055 m (111_10) to +0.091 m (93_03) unshifted. Floored, every clip has SMPL
# standing on the floor, so the head tracker's height tells the model the same about the body.
floor: true
test_fraction: 0.3
test_clips: null                       # e.g. ["16_27", "09_01"] (quoted: 16_27 is a number)
tracked_joints: [15, 20, 21]           # head, left wrist, right wrist
synthetic: null
# Validation holds out 10% of the training clips (at least one: 75_10 of the 5 shared training
# clips), never the test clips: model selection on test would flatter the numbers, and a real
# bvh_dir (all of CMU) needs the same setting. The cost on the shared clips is 4 training clips.
val_fraction: 0.1
val_on_test: false
