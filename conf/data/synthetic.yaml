# The embedded synthetic motion set: procedural AMASS-format npz files written into the cache and
# prepared by exactly the same code as AMASS. Three trackers, as S1.
name: synthetic
source: synthetic
protocol: synthetic
tracked_joints: [15, 20, 21]   # head, left wrist, right wrist
tracker_dim: 18                # values per tracker (device sources: 19, the mask appended)
synthetic:
  subjects: 8
  takes_per_subject: 8
  seconds: [4.0, 8.0]
  fps: 120.0                   # 120 Hz sources exercise the stride-2 path to 60 fps
  test_fraction: 0.2
  seed: 0
model_file: null               # optional smplh/male/model.npz; null = built-in SMPL male rest joints
betas: null
fps: 60
window: 20
val_fraction: 0.1              # training sequences held out for validation (by name hash)
val_on_test: false             # true = the release's behaviour: validate on the test split
num_workers: 0
pin_memory: false
