# An existing Ray cluster through hydra-ray-launcher (pip install -e '.[cluster]' on every node).
#   ray start --head ...   (then ray start --address=HEAD:6379 on the workers)
#   python experiments/ablate.py -m ablation=paper hydra/launcher=ray_cluster \
#       hydra.sweep.dir=/shared/sweeps/paper
# Jobs run in Ray workers, whose working directory is not yours: give an absolute
# hydra.sweep.dir on storage every node sees. Every field is an override
# (hydra.launcher.ray.remote.num_gpus=2, hydra.launcher.ray.init.address=HOST:PORT).
defaults:
  - ray

ray:
  init:
    address: ${oc.env:RAY_ADDRESS,auto}  # join the running cluster (env RAY_ADDRESS or auto)
    # hydra-ray-launcher 1.2.2 sets a 75 MB object store unless told; Ray refuses that option
    # when it joins an existing cluster, so pass it explicitly as "not set"
    object_store_memory: null
  remote:
    num_gpus: 1            # GPUs per job; its worlds are sharded over what it sees
    num_cpus: 4
