# The whole MotionMAR pipeline for one configuration (see README "Configuration").
defaults:
  - data: synthetic
  - _self_

seed: 0

paths:
  # One absolute cache shared by every job (prepared stores, trained stages); null means
  # $MMAR_CACHE_DIR, else $XDG_CACHE_HOME/mmar, else ~/.cache/mmar.
  cache_dir: null

prepare:
  workers: 2
