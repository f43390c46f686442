# Relative pose of every frame of an RGB-D folder w.r.t. its first frame (experiments/relative_pose.py).
# Schema, types and per-field comments: RelativePoseConf in experiments/relative_pose.py
# (a typo or a wrong type fails at start-up). Defaults chosen by measurement on sub-windows and
# strides of redkitchen-300-349; see docs/architecture.md.
defaults:
  - relative_pose_schema
  - _self_

data_dir: ???          # e.g. ../shared/data/redkitchen-300-349
depth_scale: 0.001     # metres per raw depth unit
first: null
last: null
stride: 1
mode: auto             # direct | chain | auto (direct, chain when frame 0 gives < chain_min_inliers)
chain_min_inliers: 30

matcher:
  name: xfeat            # sift | orb | xfeat | xfeat+lighterglue
  ratio: 0.85
  mutual: false
  max_features: 0
  top_k: 2048

depth:
  method: bilinear
  window: 5
  edge_threshold: 0.03
  min_depth: 0.3
  max_depth: 4.0

registration:
  mode: auto           # fit depth->colour similarity to this sequence's own edges
  scale: 1.0
  du: 0.0
  dv: 0.0
  num_frames: 5

ransac:
  num_hypotheses: 512
  lo_iterations: 2
  min_inliers: 6
  seed: 0

refine:                # ray-aware Gauss-Newton on the RANSAC inliers
  enabled: true
  sigma_px: 1.0
  depth_k: 0.003
  iterations: 5
  huber: 2.0

baseline: true
plot: true
