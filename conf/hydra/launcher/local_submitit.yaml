# Submitit's local executor (hydra-submitit-launcher): every Hydra job a separate process on
# this machine, with the same folder layout and logs as on Slurm, so a sweep can be tried here
# before it is sent to a cluster. python experiments/ablate.py -m ... hydra/launcher=local_submitit
defaults:
  - submitit_local

timeout_min: 60          # wall-clock limit per job, minutes
nodes: 1
tasks_per_node: 1        # > 1 with distributed.enabled=true: one engine over the tasks
gpus_per_node: 0         # CPU here; set to the GPUs a job may use
cpus_per_task: 1
# per-job logs: <sweep>/.submitit/<jobid>/<jobid>_0_log.{out,err}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
