# The default world (tshape_oakd: the T-shape under an OAK-D-like stereo depth camera) seen
# through a barrel lens: Brown–Conrady k1 = -0.25, k2 = 0.05, no tangential terms (OpenCV's
# order k1 k2 p1 p2), the size of a wide webcam's or an uncorrected machine-vision lens's
# distortion. At the image corner (normalised radius 0.59 at this fovy) a ray lands 8 % nearer
# the centre than the pinhole puts it (31 px); where the T can go over the joint range (radius
# <= 0.30 for seeds 0-19) up to 2.2 % nearer (4.4 px). The view check (tshape.view_violation)
# keeps the body inside both the raw image and the rendering; it passes for seeds 0-19.
# The frames are MuJoCo's pinhole rendering resampled through the lens
# (kpservo.sim.camera.LensWarp) before the depth noise; the raw corners, whose rays fall
# outside the rendering, are black with no depth. Same depth model and fields as tshape_oakd.
# Fields: WorldConf (kpservo/pipeline/appconfig.py).
name: tshape
lens_model: brown_conrady
lens_coeffs: [-0.25, 0.05, 0.0, 0.0]
depth_noise_kind: stereo
depth_corr_px: 6.0
depth_hole_rate: 0.05
depth_disparity_sigma_px: 0.1
depth_baseline_m: 0.075
depth_static_fraction: 0.7
depth_scale_bias: 0.005
depth_flying_px: 3
depth_subpixel_bits: null
