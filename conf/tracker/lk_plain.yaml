# Plain frame-to-frame pyramidal LK (drifts under rotation; for ablations).
name: lk
