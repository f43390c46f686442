# Slurm cluster through hydra-submitit-launcher (pip install -e '.[cluster]' on the login node).
#   python experiments/ablate.py -m ablation=paper hydra/launcher=slurm \
#       hydra.launcher.partition=gpu hydra.launcher.timeout_min=120
# One Slurm job per Hydra job (sweep cell group), submitted as one job array; every field is
# an override (hydra.launcher.<field>=...). One job over several GPUs/nodes as ONE engine
# (jax.distributed): hydra.launcher.tasks_per_node=G hydra.launcher.gpus_per_task=1
# distributed.enabled=true (README, "Running on a cluster").
defaults:
  - submitit_slurm

partition: null          # your cluster's partition (required by most clusters)
timeout_min: 60          # wall-clock limit per job, minutes
nodes: 1                 # nodes per job (> 1 only with distributed.enabled=true)
tasks_per_node: 1        # processes per node (> 1 only with distributed.enabled=true)
gpus_per_node: 1         # GPUs per node; one process's worlds are sharded over what it sees
gpus_per_task: null      # with tasks_per_node > 1: 1, so Slurm binds each task to its own GPU
cpus_per_task: 8
mem_gb: 64
array_parallelism: 32    # jobs in flight at once
# per-job logs: <sweep>/.submitit/<jobid>/<jobid>_<task>_log.{out,err}; Hydra's own
# <sweep>/<job>/ablate.log beside the job's results
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
setup:
  - export XLA_PYTHON_CLIENT_PREALLOCATE=false
