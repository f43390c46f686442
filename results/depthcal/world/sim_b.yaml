# World 'sim_b': this camera's stereo depth noise on the T-shape, measured (not guessed) by scripts/calibrate_depth.py.
# command: python scripts/calibrate_depth.py --sim --sim-sigma-px 0.2 --sim-corr-px 4 --sim-static 0.5 --sim-hole-rate 0.02 --sim-tilt-deg 25 --sim-no-post --plane-distance-m 1.0 --name sim_b --no-progress
# date: 2026-12-17 15:44 UTC; source: simulated stereo camera (sim.plane.StillPlaneCamera): plane at 1.0 m, tilt 25.0 deg, fovy 35.0 deg, seed 0
# N = 30 still frames; plane at 1.005 m (z 0.8139..1.313 m), tilt 25.0 deg; f = 634.3 px (depth image fx), b = 0.075 m
# fitted (± jackknife standard error over image tiles): sigma_d 0.1997 ± 0.0013 px (sigma_z/z at 1 m 0.42 %), static share 0.4993 ± 0.0067,
#   correlation length 4.051 ± 0.049 px (static 4.112 ± 0.094, jitter 3.99 ± 0.027), uncorrelated share 0.01578, holes 0.02 ± 0.00029
# scale bias: 0.004936 ± 9.5e-05 (against --plane-distance-m 1.0 m)
# masked: 0.0016 % of the readings (off-plane + edge band, flying pixels, outliers); flying-pixel band not measured (the model's default 3 px)
# Model: kpservo/sim/render.py (DepthNoise, kind stereo); fit: kpservo/vision/depthcal.py
# Fields: WorldConf (kpservo/pipeline/appconfig.py).
name: tshape
depth_noise_kind: stereo
depth_corr_px: 4.051
depth_hole_rate: 0.02
depth_disparity_sigma_px: 0.1997
depth_baseline_m: 0.075
depth_static_fraction: 0.4993
depth_scale_bias: 0.004936
depth_flying_px: 3
depth_subpixel_bits: null
