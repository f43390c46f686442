# @package _global_
# Static axes: keypoint count x hypothesis count x plane tilt change the compiled shapes, so
# each combination is its own job (Hydra multirun); 2 x 2 x 2 = 8 jobs, each vmapping two
# profiles over 64 worlds. On a busy 2-core CPU every job compiles for minutes: a GPU sweep.
name: shapes
worlds: 64
vmap:
  profile: [lk_anchored, sift]
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cell.num_keypoints: 64,256
      cell.num_hypotheses: 32,128
      cell.tilt_deg: 0.0,30.0
