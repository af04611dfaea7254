# gorp — device-tracked recordings (GORP: Meta Quest 3 controllers / hand tracking against OptiTrack,
# released with RPM, CVPR 2025) read from a directory: one file per sequence read by `adapter`
# (open = the documented open format of mmar.data.device; a GORP release reader registers its own,
# or is named as package.module:Class), split lists <device_dir>/splits/{train,test}.txt of paths
# relative to device_dir. Calibrated as data=gorp_sim; batches carry tracker_mask [T, 3].
defaults:
  - synthetic
  - _self_
name: gorp
source: gorp
protocol: gorp
device_dir: ${oc.env:MMAR_GORP_DIR,null}
split_dir: null                  # null: <device_dir>/splits
adapter: open
tracked_joints: [15, 20, 21]     # headset (head), left and right controller or hand (wrists)
tracker_dim: 19                  # 18 features + the validity mask
synthetic: null
calibration:
  offsets: train                 # train (fit once on the training split) | sequence | fixed
  fixed: null                    # {head: {translation: [m], rotation_deg: [rotvec]}, left, right}
  max_gap: 0.05                  # s between valid samples around a frame, else it is filled
  fill: interpolate              # interpolate | hold
