# @package _global_
# Test sizes (33 s on 2 AMD EPYC cores, 29 s of it training and evaluation): the quickstart's
# data and stages with smaller models and fewer steps (conf/model/<family>/smoke.yaml). Good
# enough to beat the mean pose on MPJPE, MPJRE and Hand PE; not a benchmark. Tests that only check
# plumbing shrink it further with overrides (tests/conftest.py, TINY).
meta:
  experiment: smoke
progress: false
