# Relative pose of every frame of an RGB-D folder w.r.t. its first frame (experiments/relative_pose.py).
# Schema, types and per-field comments: RelativePoseConf in kpservo/pipeline/relpose/config.py
# (a typo or a wrong type fails at start-up). Defaults chosen by measurement on all three
# windows in ../shared/data (redkitchen 300-349, 600-649, 900-949), judged on the worst of the
# six per-window ratios to the baseline; the evidence is in docs/architecture.md
# ("Relative pose on real frames"). The lens and the candidates for TUM fr1/rpy's gap were
# judged on all four windows at once ("Why ours lost translation on TUM fr1/rpy").
defaults:
  - relative_pose_schema
  - _self_

data_dir: ???          # e.g. ../shared/data/redkitchen-300-349
depth_scale: 0.001     # metres per raw depth unit
first: null
last: null
stride: 1
lens: true             # undistort keypoints with camera-distortion.txt (ours and the baseline)
mode: auto             # direct | chain | auto (direct, chain when frame 0 gives < chain_min_inliers)
chain_min_inliers: 30
estimator: reprojection  # reprojection (2D-3D fit, geometry.reprojection) | ku (RANSAC-KU + refine)

matcher:
  name: xfeat            # sift | orb | xfeat | xfeat+lighterglue
  ratio: 0.85
  mutual: false
  max_features: 0
  top_k: 2048

depth:
  method: nearest      # on the registered depth map (nearest-neighbour warp)
  window: 5
  edge_threshold: 0.03 # bilinear/median only
  min_depth: 0.3
  max_depth: 4.0

registration:
  mode: auto           # fit depth->colour similarity to this sequence's own edges ...
  scale: 1.0
  du: 0.0
  dv: 0.0
  bx: 0.0              # manual: colour camera centre in the depth camera frame (m)
  by: 0.0
  baseline: false      # auto: also fit (bx, by); poses are then the depth camera's
  num_frames: 5
  min_gain_px: 0.5     # ... kept only if it lowers the edge cost by >= 0.5 px
  min_gain_rel: 0.1    # ... and by >= 10 % of the identity's cost (else: identity)

ransac:
  num_hypotheses: 512
  lo_iterations: 2
  min_inliers: 6
  seed: 0

reprojection:          # estimator=reprojection
  sigma_px: 0.5
  prior_sigma_rel: 0.0015 # frame k's depth as a strong prior (0.03 .. 0.0002 measured)
  prior_shift_px: 0.0  # > 0: each match's prior sigma x (1 + image shift / this); off (docs: TUM)
  cauchy_px: 2.0
  inlier_px: 3.0
  iterations: 8
  use_prev: true

refine:                # estimator=ku: ray-aware Gauss-Newton on the RANSAC inliers
  enabled: true
  sigma_px: 1.0
  depth_k: 0.003
  iterations: 5
  huber: 2.0

baseline: true

open3d:                # Open3D's hybrid RGB-D odometry on the same pairs (bench extra; skipped, with the reason, without it)
  enabled: true
  registered: false    # false: colour and depth as the folder gives them (as the plain baseline)
  init_from_previous: true
  depth_diff_max: 0.03
  iterations: [20, 10, 5]

plot: true
