data_dir: ../shared/data/redkitchen-300-349
depth_scale: 0.001
first: null
last: null
stride: 1
mode: auto
chain_min_inliers: 30
estimator: reprojection
matcher:
  name: xfeat
  ratio: 0.85
  mutual: false
  max_features: 0
  top_k: 2048
depth:
  method: nearest
  window: 5
  edge_threshold: 0.03
  min_depth: 0.3
  max_depth: 4.0
registration:
  mode: auto
  scale: 1.0
  du: 0.0
  dv: 0.0
  bx: 0.0
  by: 0.0
  baseline: false
  num_frames: 5
  min_gain_px: 0.5
  min_gain_rel: 0.1
ransac:
  num_hypotheses: 512
  threshold_m: 0.02
  lo_iterations: 2
  min_inliers: 6
  seed: 0
refine:
  enabled: true
  sigma_px: 1.0
  depth_k: 0.003
  iterations: 5
  huber: 2.0
reprojection:
  sigma_px: 0.5
  prior_sigma_rel: 0.0015
  cauchy_px: 2.0
  inlier_px: 3.0
  iterations: 8
  use_prev: true
baseline: true
open3d:
  enabled: true
  registered: false
  init_from_previous: true
  depth_diff_max: 0.03
  iterations:
  - 20
  - 10
  - 5
plot: true
