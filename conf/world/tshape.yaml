# The simulated T-shape on two slides and a hinge (paper Sec. III-A). Fields: WorldConf.
name: tshape
fovy_deg: 35.0
slide_range_m: 0.08
hinge_range_deg: 120.0
depth_sigma_rel: 0.02
depth_noise_kind: iid
