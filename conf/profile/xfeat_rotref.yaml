# Tracker profile "xfeat_rotref", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-17; T-shape world conf/world/tshape_oakd.yaml (stereo depth, sigma_d 0.1 px, 6 px, 70 % static, bias 0.5 %, holes 5 %), 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 30 scored frames (every 6 steps), 2440 point-frames in view, 948 reports (339 outliers > 3 px), 32 reports/frame
# pixel bias +0.150, +0.009 px; inlier p90 2.33 px; runs of >= 2 missing frames 279 (mean 4.6 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.894044
depth_sigma_rel: 0
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.357595
outlier_radius_px: 92.9806
dropout_rate: 0.356673
burst_start_rate: 0.0226262
burst_end_rate: 0.0183652
depth_disparity_sigma_px: 0.0979053
depth_baseline_m: 0.075
depth_static_fraction: 0.639168
depth_stereo_corr_px: 6
depth_scale_bias: 0.00511408
quantise: false
