# @package _global_
# Smoke ablation: on a 2-core CPU in under 2 minutes once its program is in the persistent
# XLA cache (the first, cold compile alone takes 1-3 min there), and shows that success falls
# as the pixel noise rises: a check that the engine measures something. Small N, H and short
# rollouts; 3 noise levels x 24 worlds in ONE vmapped Engine.run (one compile). Depth is the
# profile's own (the calibrated stereo terms of the default world, no i.i.d. term). Before the
# stereo profiles and the rank rule with the commands' share this lowered an i.i.d. depth noise
# to 0.1 %, since with 48 keypoints that noise alone hid the rotation rank; it is no longer
# needed (adding it back gives 1.00 / 0.54 / 0.00 against 1.00 / 0.50 / 0.00 without).
name: smoke
worlds: 24
engine:
  num_keypoints: 48
  num_hypotheses: 32
  ident_steps: 80
  servo_steps: 100
cell:
  profile: lk_anchored
vmap:
  pixel_sigma_px: [0.3, 3.0, 12.0]
