source: sim
recordings: []
methods:
- xfeat+rotref
- lk
- sift
sim:
  per_kind: 5
  seed: 0
  translation_steps: 16
  rotation_steps: 36
  linear_m_s: 0.3
  turns: 1.05
  heading_spread_deg: 15.0
  position_spread_m: 0.05
  velocity_noise_rel: 0.02
  width: 640
  height: 400
analysis:
  min_displacement_px: 10.0
  max_seeds: 1000
  tracker: lk
  num_refs: 12
  xfeat_top_k: 1024
  mask_dilate_px: 8
  ratio_threshold: 10.0
  num_hypotheses: 256
  threshold_m: 0.02
  refine: ray
  seed: 0
acceptance_min: 4
keep_recordings: false
torch_threads: 1
figures: true
