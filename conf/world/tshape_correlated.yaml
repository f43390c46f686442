# Stress world: the T-shape with a 2 % spatially correlated depth field (8 px), redrawn every
# frame. Far harsher than a real stereo camera (2 % at 1 m is a disparity error of ~0.66 px
# against ~0.1 px): a robustness test of the estimator, not a sensor model (that is
# tshape_oakd). Fields: WorldConf (kpservo/pipeline/appconfig.py).
name: tshape
depth_sigma_rel: 0.02
depth_noise_kind: correlated
