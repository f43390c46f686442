# The T-shape under an OAK-D-like active-stereo depth camera (the main job's default world).
# Depth error in the disparity domain, sigma_z = z^2 sigma_d / (f b): at 1 m with this camera's
# f (634 px) about 2 mm, correlated over a few pixels, 70 % of it a static per-pixel bias that
# averaging still frames does not remove, a 0.5 % scale bias, flying pixels at the T's edges and
# 5 % holes. Model and the source of each default: kpservo/sim/render.py (DepthNoise).
# Fields: WorldConf (kpservo/pipeline/appconfig.py).
name: tshape
depth_noise_kind: stereo
depth_corr_px: 6.0
depth_hole_rate: 0.05
depth_disparity_sigma_px: 0.1
depth_baseline_m: 0.075
depth_static_fraction: 0.7
depth_scale_bias: 0.005
depth_flying_px: 3
depth_subpixel_bits: null
