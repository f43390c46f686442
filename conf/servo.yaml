# experiments/servo.py: identification then PBVS on the simulated T-shape (the README's main job).
# Every field is typed and documented in kpservo/pipeline/appconfig.py (AppConf); unknown keys
# and wrong types fail at start-up. Override anything: python experiments/servo.py world.seed=3
defaults:
  - app_schema
  - world: tshape_oakd
  - tracker: lk_anchored
  - matcher: sift
  - controller: paper
  - _self_

hydra:
  run:
    dir: outputs/servo/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/servo/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
