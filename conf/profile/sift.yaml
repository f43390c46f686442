# Tracker profile "sift", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-17; T-shape world conf/world/tshape_oakd.yaml (stereo depth, sigma_d 0.1 px, 6 px, 70 % static, bias 0.5 %, holes 5 %), 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 60 scored frames (every 3 steps), 5180 point-frames in view, 3401 reports (127 outliers > 3 px), 57 reports/frame
# pixel bias -0.016, +0.040 px; inlier p90 0.40 px; runs of >= 2 missing frames 325 (mean 4.0 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.138393
depth_sigma_rel: 0
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.037342
outlier_radius_px: 200
dropout_rate: 0.194363
burst_start_rate: 0.0176024
burst_end_rate: 0.0617825
depth_disparity_sigma_px: 0.0956317
depth_baseline_m: 0.075
depth_static_fraction: 0.685703
depth_stereo_corr_px: 6
depth_scale_bias: 0.00515223
quantise: false
