# gorp_sim — GORP-like VR device conditions simulated on AMASS-format motion (mmar.data.gorp_sim):
# controllers held in the palm and a headset in front of the head (rigid offsets), sampled at the
# device's own jittered rate, late, noisy, with bursts of lost tracking. The recordings are written
# in the open device format (mmar.data.device) into the cache and prepared by the same reader as
# real GORP files (data=gorp). Batches carry tracker_mask [T, 3] (1 observed, 0 filled).
# Every default below is an *assumed* Meta Quest 3 value, not a measured one (GORP's statistics are
# unpublished). rate 60 with every other knob 0 (offsets included) gives the clean features exactly.
defaults:
  - synthetic
  - _self_
name: gorp_sim
source: gorp_sim
protocol: gorp_sim
tracked_joints: [15, 20, 21]     # the devices: headset (head), left and right controller (wrists)
tracker_dim: 19                  # 18 features + the validity mask (mmar.data.device.with_mask)
base:                            # the motion to put devices on: any AMASS-format source config
  source: synthetic              # synthetic | cmu | folder | amass (with that source's fields)
  synthetic: ${..synthetic}      # the embedded set, as data=synthetic (its overrides apply)
  bvh_dir: ${oc.env:MMAR_BVH_DIR,null}   # source cmu: e.g. ../shared/mocap/cmu (see gorp_sim_cmu)
  root: null                     # source folder
  amass_root: ${oc.env:MMAR_AMASS_ROOT,null}   # source amass, with protocol and split_dir
  protocol: S1
  split_dir: ${oc.env:MMAR_SPLIT_DIR,null}
devices:
  rate: 72.0                     # Hz; Quest 3 tracks at its refresh rate: 72 (default), 90 or 120
  jitter_ms: 1.0                 # std of the irregularity of sample times (the stamps are exact)
  latency_ms: 10.0               # a sample stamped t shows the body at t - latency
  position_noise_mm: 1.0         # std per axis, per sample
  rotation_noise_deg: 0.5        # std per axis of a device-frame rotation vector, per sample
  dropout_rate: 0.05             # tracking-loss bursts per second per controller (Poisson)
  dropout_seconds: 0.5           # mean burst length (exponential): hands out of the cameras' view
  head_dropout_rate: 0.0         # inside-out headset tracking rarely loses itself
  left_kind: controller          # controller | hand (hand tracking: give the hand offsets)
  right_kind: controller
  offsets:                       # device pose in its joint's frame (SMPL joint axes: x left, y up,
    head:                        # z forward): translation m, rotation_deg a rotation vector
      translation: [0.0, 0.08, 0.09]     # optical centre 8 cm above, 9 cm before the head joint
      rotation_deg: [-10.0, 0.0, 0.0]
    left:
      translation: [0.08, -0.02, 0.01]   # the grip, 8 cm along the hand, in the palm
      rotation_deg: [0.0, -20.0, -35.0]
    right:
      translation: [-0.08, -0.02, 0.01]
      rotation_deg: [0.0, 20.0, 35.0]
  seed: 0                        # with the sequence name, seeds every draw
adapter: open                    # how recordings are read (the simulated ones: the open format)
calibration:                     # mmar.data.calibration
  offsets: train                 # train (fit once on the training split) | sequence | fixed
  fixed: null                    # offsets: fixed: {head: {translation, rotation_deg}, left, right}
  max_gap: 0.05                  # s between valid samples around a frame, else it is filled
  fill: interpolate              # interpolate | hold (the last valid pose)
