# Local multirun: jobs in parallel processes through hydra-joblib-launcher (installed). Each
# job compiles its own Engine; jobs with the same static config share it through the
# persistent XLA cache (AblateConf.jax_cache_dir). Two jobs fit this 2-core machine.
defaults:
  - joblib

n_jobs: 2
backend: loky
prefer: processes
