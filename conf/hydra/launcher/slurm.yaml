# Slurm cluster: one job per node-GPU through hydra-submitit-launcher. The plugin is NOT
# installed here (pip install hydra-submitit-launcher on the cluster's login node); this file
# only fixes the settings. Use: python experiments/ablate.py ablation=paper hydra/launcher=slurm
defaults:
  - submitit_slurm

timeout_min: 60          # wall-clock limit per job
nodes: 1
tasks_per_node: 1
gpus_per_node: 1         # a job's worlds are sharded over the GPUs it sees (Engine devices)
cpus_per_task: 8
mem_gb: 64
partition: null          # your cluster's partition
array_parallelism: 32    # jobs in flight at once
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
setup:
  - export XLA_PYTHON_CLIENT_PREALLOCATE=false
