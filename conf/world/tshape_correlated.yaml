# The T-shape with spatially correlated (stereo-like) depth noise instead of i.i.d. noise.
name: tshape
depth_sigma_rel: 0.02
depth_noise_kind: correlated
