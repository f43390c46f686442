# @package _global_
# Smoke ablation: on a 2-core CPU in under 2 minutes once its program is in the persistent
# XLA cache (the first, cold compile alone takes 1-3 min there), and shows that success falls
# as the pixel noise rises: a check that the engine measures something. Small N, H and short
# rollouts; 3 noise levels x 24 worlds in ONE vmapped Engine.run (one compile). The depth
# noise is lowered from the calibrated 0.5 % to 0.1 %: with only 48 keypoints the calibrated
# depth noise alone hides the rotation rank (d_r = 3), whatever the pixel noise.
name: smoke
worlds: 24
engine:
  num_keypoints: 48
  num_hypotheses: 32
  ident_steps: 80
  servo_steps: 100
cell:
  profile: lk_anchored
  depth_sigma_rel: 0.001
vmap:
  pixel_sigma_px: [0.3, 3.0, 12.0]
