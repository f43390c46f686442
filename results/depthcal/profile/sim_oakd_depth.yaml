# Tracker-profile depth section of 'sim_oakd' (the TrackerProfile stereo fields), measured (not guessed) by scripts/calibrate_depth.py.
# command: python scripts/calibrate_depth.py --sim --plane-distance-m 1.0 --name sim_oakd --no-progress
# date: 2026-12-17 15:44 UTC; source: simulated stereo camera (sim.plane.StillPlaneCamera): plane at 1.0 m, tilt 10.0 deg, fovy 35.0 deg, a box on it, seed 0
# N = 30 still frames; plane at 1.005 m (z 0.923..1.103 m), tilt 10.0 deg; f = 634.3 px (depth image fx), b = 0.075 m
# fitted (± jackknife standard error over image tiles): sigma_d 0.09951 ± 0.0013 px (sigma_z/z at 1 m 0.209 %), static share 0.6984 ± 0.0078,
#   correlation length 6.069 ± 0.15 px (static 6.161 ± 0.23, jitter 5.868 ± 0.051), uncorrelated share 0.02018, holes 0.05 ± 0.0008
# scale bias: 0.004951 ± 9.2e-05 (against --plane-distance-m 1.0 m)
# masked: 15 % of the readings (off-plane + edge band, flying pixels, outliers); flying-pixel band not measured (the model's default 3 px)
# Model: kpservo/sim/render.py (DepthNoise, kind stereo); fit: kpservo/vision/depthcal.py
# Fields: kpservo.sim.observe.TrackerProfile; merge into a conf/profile/<tracker>.yaml (whose depth_sigma_rel then holds only what the tracker adds).
depth_disparity_sigma_px: 0.09951
depth_baseline_m: 0.075
depth_static_fraction: 0.6984
depth_stereo_corr_px: 6.069
depth_scale_bias: 0.004951
