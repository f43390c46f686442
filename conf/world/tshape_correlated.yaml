# Stress world: the T-shape with a 2 % spatially correlated depth field (8 px), redrawn every
# frame. Far harsher than a real stereo camera (2 % at 1 m is a disparity error of ~0.66 px
# against ~0.1 px): a robustness test of the estimator, not a sensor model (that is
# tshape_oakd). Its error has no static part, so the identification's re-measurement of the
# reference depth through the poses has nothing to remove and only adds their noise: run it with
# identify.reference_passes=0 (python experiments/servo.py world=tshape_correlated
# identify.reference_passes=0; scripts/servo_seeds.py --reference-passes 0). Fields: WorldConf
# (kpservo/pipeline/appconfig.py).
name: tshape
depth_sigma_rel: 0.02
depth_noise_kind: correlated
