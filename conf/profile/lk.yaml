# Tracker profile "lk", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-17; T-shape world conf/world/tshape_oakd.yaml (stereo depth, sigma_d 0.1 px, 6 px, 70 % static, bias 0.5 %, holes 5 %), 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 180 scored frames (every 1 steps), 48480 point-frames in view, 46563 reports (19 outliers > 3 px), 259 reports/frame
# pixel bias -0.002, +0.002 px; inlier p90 0.11 px; runs of >= 2 missing frames 67 (mean 4.6 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.023757
depth_sigma_rel: 0
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.000408049
outlier_radius_px: 7.55776
dropout_rate: 0.0359388
burst_start_rate: 8.74353e-05
burst_end_rate: 1e-06
depth_disparity_sigma_px: 0.0962256
depth_baseline_m: 0.075
depth_static_fraction: 0.685087
depth_stereo_corr_px: 6
depth_scale_bias: 0.00521469
quantise: false
