# Tracker profile "lk", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-13; T-shape world, fovy 35 deg, slides +-8 cm, hinge +-120 deg, 2 % iid depth noise, 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 180 scored frames (every 1 steps), 48480 point-frames in view, 48301 reports (21 outliers > 3 px), 268 reports/frame
# pixel bias -0.002, +0.002 px; inlier p90 0.11 px; runs of >= 2 missing frames 4 (mean 44.8 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.0237405
depth_sigma_rel: 0.00498141
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.000434774
outlier_radius_px: 7.56216
dropout_rate: 1e-06
burst_start_rate: 8.28072e-05
burst_end_rate: 1e-06
quantise: false
