# The whole pipeline for one configuration: prepare -> the model family's stages (MotionMAR:
# tokenizer -> generator -> refiner) -> online test evaluation -> one results record. A stage's
# defaults are its section dataclass (the released S1 setting, docs/model.md; mmar/stages/*.py,
# listed by mmar/families); conf/model/<family>.yaml and its conf/model/<family>/<experiment>.yaml
# carry only what differs, then `experiment`, `recipe` and `ablation` override them.
defaults:
  - _self_
  - data: synthetic
  - model: motionmar
  - trainer: cpu
  - logger: csv
  - experiment: quickstart
  - recipe: release     # release | paper: where the paper states other settings than the code
  - weights: trained    # trained | official: the release's weights (mmar import-official)
  - ablation: none

seed: 0
progress: true                            # progress bars (tests turn them off)

meta:   # labels for records and tables; each group file sets its own
  model: motionmar
  experiment: null
  ablation: none
  recipe: release      # conf/recipe
  sweep: null          # sweep files set it; W&B groups a sweep's runs by it

paths:
  # One absolute cache shared by every job (prepared stores, trained stages); null means
  # $MMAR_CACHE_DIR, else $XDG_CACHE_HOME/mmar, else ~/.cache/mmar.
  cache_dir: null
  results_dir: null    # null: <repo>/results (records go to results_dir/runs)
  output_dir: ${hydra:runtime.output_dir}   # this job's logs (Hydra's per-job folder)

prepare:
  workers: 2

# Lightning callbacks for every stage's fit, by name: {name: {_target_: ..., ...}} (they are
# part of the stage's cache key: a callback may change what is trained).
callbacks: {}
