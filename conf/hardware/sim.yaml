# The MuJoCo twin of the RVR+ (kpservo.sim.rvr.RVRTwinConfig); --robot sim --camera sim.
seed: 0                     # textures, depth noise, velocity noise
width: 640                  # image width, pixels
height: 400                 # image height, pixels
velocity_noise_rel: 0.02    # per-command multiplicative noise on (v, ω), std fraction
track_asymmetry: 0.01       # right tread faster by this fraction (drifts left on straights)
slip: 0.03                  # longitudinal slip: the treads deliver (1 - slip) of their speed
workspace_margin_px: 4      # the run stops when the robot's top plate leaves the image (this margin)
