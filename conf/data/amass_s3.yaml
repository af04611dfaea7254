# S3 — MotionMAR / SAGE random 90/10 split over 14 AMASS subsets (11753 train / 1307 test).
# (The paper's text says "12 datasets"; the published lists cover 14 subset folders.)
defaults:
  - amass_s1
  - _self_
name: amass_s3
protocol: S3
