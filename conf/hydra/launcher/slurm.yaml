# @package hydra.launcher
# Hydra's submitit launcher on SLURM (pip install -e ".[cluster]"): one SLURM job per sweep job,
#   python train.py -m hydra/launcher=slurm hydra.launcher.partition=<gpu> -cd sweeps -cn ablation
# Jobs that need the same stage wait on its lock in the shared cache (paths.cache_dir must be on a
# file system every node sees) instead of training it twice. Several GPUs per job: one task per
# GPU, found by Lightning's SLURM environment, with the trainer asking for as many:
#   ... hydra.launcher.gpus_per_node=4 trainer=ddp trainer.devices=4
# A job preempted or at its time limit gets submitit's signal (USR2, signal_delay_s before the
# end): the stage checkpoints after its current step and the job is requeued, up to
# max_num_timeout times; the requeued job resumes from that checkpoint (mmar.preemption).
defaults:
  - submitit_slurm

partition: null
gpus_per_node: 1
tasks_per_node: ${.gpus_per_node}   # one process per GPU
cpus_per_task: 8                    # loader workers: data.num_workers
mem_gb: 64
timeout_min: 1440
signal_delay_s: 120
max_num_timeout: 20
additional_parameters: {}           # any other sbatch option, e.g. {account: my-account}
