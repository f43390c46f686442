# A Ray cluster of this machine alone, started by the sweep itself and stopped when it ends,
# listening on loopback only (hydra-ray-launcher; tests/cluster runs it).
#   python experiments/ablate.py -m ... hydra/launcher=ray_local hydra.sweep.dir=$PWD/multirun/x
# Give an absolute hydra.sweep.dir: jobs run in Ray workers with their own working directory.
# Ray turns 127.0.0.1 into this host's network address unless RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
# is in the environment (then every Ray server binds 127.0.0.1; tests/cluster sets it).
defaults:
  - ray

ray:
  init:
    address: null          # start a new local cluster
    _node_ip_address: 127.0.0.1
    include_dashboard: false
    num_cpus: 2            # job slots here
    num_gpus: 0
  remote:
    num_cpus: 1            # one job per slot
    num_gpus: 0
