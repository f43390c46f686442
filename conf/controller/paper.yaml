# Decoupled PD with the paper's gains (Sec. III-A): u = M^-1 (kp e + kd de) / dt.
kp: 0.2
kd: 0.3
derivative_alpha: 0.5
tol_t_m: 0.003
tol_r_deg: 0.5
hold_steps: 5
max_steps: 300
