name: paper
worlds: 256
seed: 0
max_batch: 4096
world:
  fovy_deg: 35.0
  slide_range_m: 0.08
  hinge_range_deg: 120.0
  max_tilt_deg: 30.0
  dt_s: 0.1
  substeps: 10
engine:
  num_keypoints: 128
  num_hypotheses: 128
  ident_steps: 120
  servo_steps: 300
  ransac_min_inliers: 6
  ident_init_fraction: 0.25
  servo_range_fraction: 0.5
  tol_t_m: 0.005
  tol_r_deg: 1.0
  hold_steps: 5
  derivative_alpha: 0.3
cell:
  profile: lk_anchored
  pixel_noise_scale: 1.0
  pixel_sigma_px: null
  depth_sigma_rel: null
  outlier_rate: null
  dropout_rate: null
  gains: paper
  ransac_threshold_m: 0.02
  tilt_deg: null
  num_keypoints: null
  num_hypotheses: null
vmap:
  profile:
  - lk_anchored
  - sift
  - xfeat
  - xfeat_rotref
  pixel_noise_scale: null
  pixel_sigma_px:
  - 0.25
  - 0.5
  - 1.0
  - 2.0
  - 4.0
  depth_sigma_rel: null
  outlier_rate: null
  dropout_rate: null
  gains:
  - paper
  - soft
  - stiff
  ransac_threshold_m: null
gain_sets:
  paper:
  - 0.2
  - 0.3
  soft:
  - 0.1
  - 0.2
  stiff:
  - 0.4
  - 0.3
profile_dir: null
jax_cache_dir: /tmp/kpservo_gpu_figures_cache_5386
aggregate: true
write_worlds: true
distributed:
  enabled: false
  coordinator: null
  port: null
  num_processes: null
  process_id: null
  cpu_collectives: gloo
  timeout_s: 300
