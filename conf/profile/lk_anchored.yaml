# Tracker profile "lk_anchored", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-17; T-shape world conf/world/tshape_oakd.yaml (stereo depth, sigma_d 0.1 px, 6 px, 70 % static, bias 0.5 %, holes 5 %), 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 180 scored frames (every 1 steps), 48480 point-frames in view, 46367 reports (13 outliers > 3 px), 258 reports/frame
# pixel bias -0.001, -0.000 px; inlier p90 0.07 px; runs of >= 2 missing frames 102 (mean 4.9 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.0187615
depth_sigma_rel: 0
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.000280372
outlier_radius_px: 10.271
dropout_rate: 0.0362354
burst_start_rate: 0.000919749
burst_end_rate: 0.108155
depth_disparity_sigma_px: 0.0958749
depth_baseline_m: 0.075
depth_static_fraction: 0.68432
depth_stereo_corr_px: 6
depth_scale_bias: 0.00521398
quantise: false
