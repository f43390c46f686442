# experiments/identify.py: the identification stage alone; saves identification.npz into the
# run directory (reuse it with experiments/servo.py identification=PATH).
defaults:
  - app_schema
  - world: tshape_oakd
  - tracker: lk_anchored
  - matcher: sift
  - controller: paper
  - _self_

gt_baseline: false

hydra:
  run:
    dir: outputs/identify/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
