# experiments/servo_chain.py: identify an unknown serial chain from keypoint tracks, then servo
# every joint to a goal configuration (keypoint level). Every field is typed and documented in
# kpservo/pipeline/chain_appconfig.py (ChainAppConf); unknown keys and wrong types fail at
# start-up. Override anything: python experiments/servo_chain.py world=arm_rpr world.seed=3
defaults:
  - chain_app_schema
  - world: arm_rrr
  - _self_

hydra:
  run:
    dir: outputs/servo_chain/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/servo_chain/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
