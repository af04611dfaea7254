# Weights & Biases: offline unless WANDB_MODE=online is set, so nothing leaves the machine by default.
# One W&B run per job (every stage's losses and metrics, prefixed by stage), the final metrics as a
# table, and a sweep's runs grouped by meta.sweep.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: mmar
  group: ${oc.select:meta.sweep,null}
