# @package _global_
# Paper-scale ablation: 4 calibrated tracker profiles x 5 pixel-noise levels x 3 gain
# sets x 256 worlds, at the benchmark's sizes (N = 128 keypoints, H = 128 hypotheses, T = 120,
# <= 300 servo steps). One job per profile (Hydra multirun over cell.profile; joblib locally,
# slurm/ray on a cluster); inside a job, noise x gains x worlds = 3840 rollouts run vmapped.
# Every other profile field (outliers, dropouts, bursts, depth noise) stays as measured.
#   python experiments/ablate.py ablation=paper                     # GPU-sized
#   python experiments/ablate.py ablation=paper worlds=64 hydra.sweep.dir=results/ablation_paper
name: paper
worlds: 256
max_batch: 1024
engine:
  num_keypoints: 128
  num_hypotheses: 128
  ident_steps: 120
  servo_steps: 300
vmap:
  pixel_sigma_px: [0.25, 0.5, 1.0, 2.0, 4.0]
  gains: [paper, soft, stiff]
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cell.profile: lk_anchored,sift,xfeat,xfeat_rotref
