# Tracker profile "xfeat", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-17; T-shape world conf/world/tshape_oakd.yaml (stereo depth, sigma_d 0.1 px, 6 px, 70 % static, bias 0.5 %, holes 5 %), 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 30 scored frames (every 6 steps), 2440 point-frames in view, 979 reports (440 outliers > 3 px), 33 reports/frame
# pixel bias +0.046, +0.018 px; inlier p90 2.33 px; runs of >= 2 missing frames 277 (mean 4.5 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.831063
depth_sigma_rel: 0
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.449438
outlier_radius_px: 82.6264
dropout_rate: 0.339286
burst_start_rate: 0.0242752
burst_end_rate: 0.022655
depth_disparity_sigma_px: 0.100411
depth_baseline_m: 0.075
depth_static_fraction: 0.646831
depth_stereo_corr_px: 6
depth_scale_bias: 0.00510049
quantise: false
