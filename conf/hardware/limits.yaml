# Safety limits of scripts/rvr_run.py (kpservo.hardware.safety.SafeActuator), for every robot.
max_linear_m_s: 0.4         # cap on |v|, m/s; commands beyond are clipped (with a warning)
max_angular_rad_s: 2.0      # cap on |ω|, rad/s (the rotation sequence needs ~1.83)
max_duration_s: 60.0        # a run stops after this long from its first command, s
