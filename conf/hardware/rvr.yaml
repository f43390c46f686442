# Sphero RVR+ over its UART (kpservo.hardware.rvr.RVRDriver); scripts/rvr_run.py --robot rvr.
port: /dev/ttyS0            # serial device (Raspberry Pi UART in Sphero's set-up); --port overrides
baud: 115200                # UART rate of the RVR
max_linear_m_s: 0.5         # driver-level clip of |v|, m/s (the run script's own caps sit in front)
max_angular_rad_s: 2.0      # driver-level clip of |ω|, rad/s
watchdog_timeout_s: 0.5     # stop when no command arrives within this while moving, s
response_timeout_s: 2.0     # bound on every request that waits for an answer, s
wake_settle_s: 2.0          # pause after wake before driving (Sphero's examples: 2 s)
drive_mode: rc_si           # rc_si (closed-loop v + yaw rate) or raw_motors (open loop, old firmware)
