# Tracker profile "xfeat_rotref", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-13; T-shape world, fovy 35 deg, slides +-8 cm, hinge +-120 deg, 2 % iid depth noise, 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 30 scored frames (every 6 steps), 2440 point-frames in view, 983 reports (349 outliers > 3 px), 33 reports/frame
# pixel bias +0.155, +0.010 px; inlier p90 2.34 px; runs of >= 2 missing frames 271 (mean 4.6 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.890534
depth_sigma_rel: 0.00443687
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.355036
outlier_radius_px: 93.0534
dropout_rate: 0.322008
burst_start_rate: 0.0239995
burst_end_rate: 0.0197735
quantise: false
