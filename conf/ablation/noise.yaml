# @package _global_
# Noise ablation on the pipeline's tracker (anchored LK): pixel noise x depth noise x outlier
# rate, all traced, so the whole grid (4 x 3 x 3 cells x 64 worlds) runs in one job.
name: noise
worlds: 64
engine:
  num_keypoints: 128
  num_hypotheses: 128
cell:
  profile: lk_anchored
vmap:
  pixel_sigma_px: [0.25, 1.0, 4.0, 8.0]
  depth_sigma_rel: [0.002, 0.005, 0.02]
  outlier_rate: [0.0, 0.2, 0.4]
