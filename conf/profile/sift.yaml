# Tracker profile "sift", measured (not guessed) against rendered ground truth.
# command: python scripts/calibrate_profiles.py
# date: 2026-12-13; T-shape world, fovy 35 deg, slides +-8 cm, hinge +-120 deg, 2 % iid depth noise, 5x5 median depth sampling
# samples: 3 sequences (seeds 100..102), 60 scored frames (every 3 steps), 5180 point-frames in view, 3535 reports (132 outliers > 3 px), 59 reports/frame
# pixel bias -0.016, +0.040 px; inlier p90 0.40 px; runs of >= 2 missing frames 295 (mean 4.1 scored frames)
# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).
pixel_sigma_px: 0.139197
depth_sigma_rel: 0.00513561
depth_corr_weight: 0
depth_corr_px: 30
outlier_rate: 0.0373409
outlier_radius_px: 200
dropout_rate: 0.157598
burst_start_rate: 0.019147
burst_end_rate: 0.0665238
quantise: false
