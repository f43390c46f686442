# Pyramidal Lucas–Kanade with a forward–backward check, re-anchored every step to the frame the
# points were seeded in (no drift; kpservo/vision/trackers/anchored.py).
name: lk_anchored
