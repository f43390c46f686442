# Tracker profile "xfeat", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-13; T-shape world, fovy 35 deg, slides +-8 cm, hinge +-120 deg, 2 % iid depth noise, 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 30 scored frames (every 6 steps), 2440 point-frames in view, 1012 reports (455 outliers > 3 px), 34 reports/frame
# pixel bias +0.055, +0.028 px; inlier p90 2.31 px; runs of >= 2 missing frames 272 (mean 4.5 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.826373
depth_sigma_rel: 0.00454981
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.449605
outlier_radius_px: 81.948
dropout_rate: 0.309895
burst_start_rate: 0.0256658
burst_end_rate: 0.0245274
quantise: false
