# @package hydra.launcher
# Hydra's submitit launcher on this machine (pip install -e ".[cluster]"): every sweep job in its
# own process, all at once, with the cluster's requeue-on-preemption (submitit's local executor;
# what the tests run). One process per job: trainer.devices > 1 needs hydra/launcher=slurm.
defaults:
  - submitit_local

timeout_min: 600
gpus_per_node: 0
tasks_per_node: 1
cpus_per_task: 1
