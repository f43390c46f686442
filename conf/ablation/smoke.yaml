# @package _global_
# Smoke ablation: runs on a 2-core CPU in under 2 minutes and shows that success falls as the
# pixel noise rises (a check that the engine measures something). Small N, H, short rollouts;
# 3 noise levels x 24 worlds in ONE vmapped Engine.run (one compile).
name: smoke
worlds: 24
engine:
  num_keypoints: 48
  num_hypotheses: 32
  ident_steps: 60
  servo_steps: 100
cell:
  profile: lk_anchored
vmap:
  pixel_sigma_px: [0.25, 3.0, 12.0]
