# Tracker profile "lk_anchored", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-13; T-shape world, fovy 35 deg, slides +-8 cm, hinge +-120 deg, 2 % iid depth noise, 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 180 scored frames (every 1 steps), 48480 point-frames in view, 48099 reports (13 outliers > 3 px), 267 reports/frame
# pixel bias -0.001, -0.001 px; inlier p90 0.07 px; runs of >= 2 missing frames 39 (mean 9.4 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.0187682
depth_sigma_rel: 0.00497889
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.000270276
outlier_radius_px: 10.271
dropout_rate: 0.000214552
burst_start_rate: 0.000929057
burst_end_rate: 0.111448
quantise: false
