# The paper's PD (Sec. III-A): u = M^-1 (kp e + kd de) / dt with kp = 0.2, kd = 0.3 per step.
# Every value is the schema's default (kpservo/control/settings.py, ControllerConfig, where
# each default is written once with its reason); set any field here or on the command line,
# e.g. python experiments/servo.py controller.kp=0.3
