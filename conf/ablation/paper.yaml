# @package _global_
# Paper-scale ablation: 4 calibrated tracker profiles x 5 pixel-noise levels x 3 gain
# sets x 256 worlds = 15,360 rollouts, at the benchmark's sizes (N = 128 keypoints,
# H = 128 hypotheses, T = 120, <= 300 servo steps). The four profiles share their static
# fields (quantise, num_fourier), so every axis is traced: ONE job, one compiled program
# (cached under jax_cache_dir), the 60 cells x 256 worlds in chunks of max_batch worlds.
# (Until the speed issue this was a multirun over cell.profile, one job and one compile per
# profile; the per-world results are the same: every cell gets the same world keys.)
#   python experiments/ablate.py ablation=paper                     # GPU-sized
#   python experiments/ablate.py ablation=paper worlds=64 max_batch=1024 engine.servo_steps=120
#       # CPU-sized: 3,840 rollouts in ~42 min on a 2-core CPU (README, "Ablations")
name: paper
worlds: 256
max_batch: 4096
engine:
  num_keypoints: 128
  num_hypotheses: 128
  ident_steps: 120
  servo_steps: 300
vmap:
  profile: [lk_anchored, sift, xfeat, xfeat_rotref]
  pixel_sigma_px: [0.25, 0.5, 1.0, 2.0, 4.0]
  gains: [paper, soft, stiff]
