# Luxonis OAK-D Pro through DepthAI v3 (kpservo.hardware.oakd.OakDCamera); --camera oakd.
width: 640                  # colour and aligned depth width, pixels (paper: 640x400)
height: 400                 # height, pixels
fps: 10.0                   # frame rate (paper: 10 fps); --fps overrides; the control dt is 1/fps
preset: DEFAULT             # StereoDepth preset (DEFAULT, ROBOTICS, HIGH_DETAIL, ...)
timeout_s: 2.0              # capture() raises when no synchronised pair arrives in this time
ir_projector: 0.0           # dot-projector intensity in [0, 1] (0 = off)
