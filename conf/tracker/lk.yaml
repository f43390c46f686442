# Frame-to-frame pyramidal LK with a forward-backward check and per-point affine template
# refinement (kpservo/vision/trackers/lk.py; about 10x slower than the anchored tracker).
name: lk
