# Ray cluster through hydra-ray-launcher (ray_aws) or the local Ray launcher. The plugin is NOT
# installed here (pip install hydra-ray-launcher); this file only fixes the settings.
# Use: python experiments/ablate.py ablation=paper hydra/launcher=ray
defaults:
  - ray

ray:
  init:
    address: auto          # join the running cluster (ray start --head on the head node)
  remote:
    num_gpus: 1            # one GPU per job; its worlds are sharded over what it sees
    num_cpus: 4
