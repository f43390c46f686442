# @package _global_
# Smoke ablation: on a 2-core CPU in under 2 minutes once its program is in the persistent
# XLA cache (the first, cold compile alone takes 1-3 min there), and shows that success falls
# as the pixel noise rises: a check that the engine measures something. Small N, H and short
# rollouts; 3 noise levels x 24 worlds in ONE vmapped Engine.run (one compile). Depth: the
# profile's stereo terms plus a 0.1 % i.i.d. term (the profiles' own i.i.d. term is 0). The
# extra term dates from the i.i.d. profiles, where it lowered the calibrated 0.5 %; it no
# longer changes the figures (1.00 / 0.54 / 0.00 with it, 1.00 / 0.50 / 0.00 with
# cell.depth_sigma_rel=null), and it stays because the cluster tests' round-off tolerances
# (tests/cluster/test_distributed.py) were set on the worlds it gives.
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
