# S2 — the S1 split with a fourth tracker on the pelvis (joints 0, 15, 20, 21, pelvis first).
defaults:
  - amass_s1
  - _self_
name: amass_s2
tracked_joints: [0, 15, 20, 21]
