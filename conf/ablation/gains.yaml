# @package _global_
# Gain ablation: PD gain sets on two profiles, one job (gains and profile are traced).
name: gains
worlds: 64
engine:
  num_keypoints: 128
  num_hypotheses: 128
gain_sets:
  paper: [0.2, 0.3]
  soft: [0.1, 0.2]
  stiff: [0.4, 0.3]
  p_only: [0.2, 0.0]
  fast: [0.6, 0.4]
vmap:
  profile: [lk_anchored, sift]
  gains: [paper, soft, stiff, p_only, fast]
