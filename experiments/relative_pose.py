"""Relative pose of every frame of a real RGB-D folder w.r.t. its first frame.

    python experiments/relative_pose.py data_dir=../shared/data/redkitchen-300-349 [key=value ...]

Per frame k: match frame s = 0 ↔ frame k (per-frame matcher), sample depth at both keypoint
sets, estimate the pose, compare with the folder's poses (camera-to-world; the pose of k
relative to s is ``inv(pose_k) @ pose_s``).

Estimators run side by side on the same frame pairs (``kpservo.pipeline.relpose``):

- ``baseline``: SIFT + Lowe ratio 0.85 + nearest-pixel depth + 3-point RANSAC-Kabsch, colour
  and depth taken as registered (what a plain pipeline does; fixed, not configurable), with the
  same lens model as ours (``lens``: the folder's ``camera-distortion.txt``; keypoints
  undistorted before back-projection and the pixel fit, depth read at the raw pixel);
- ``open3d``: Open3D's hybrid RGB-D odometry (``compute_rgbd_odometry`` with
  ``RGBDOdometryJacobianFromHybridTerm``), where the ``bench`` extra is installed; otherwise
  metrics.json says ``"open3d": {"available": false, "reason": ...}`` and the run goes on;
- ours (config below, defaults picked by measurement on all three redkitchen windows, see
  docs/architecture.md): depth registered to colour by a similarity fitted to the sequence's
  own edges where that fit clearly beats the identity (no ground truth), matcher + depth
  sampling, then ``estimator=reprojection``:
  ``kpservo.geometry.reprojection.estimate_pose_reprojection`` with the 3D points of frame s,
  the keypoints of frame k and frame k's depth at them as the prior (RANSAC-KU for inliers
  and a start, Levenberg–Marquardt on the reprojection error started from the KU pose and
  the previous frame's pose, inliers re-chosen in the image). Direct to frame 0, falling back
  to chaining through the previous frame when frame 0 has too few inliers.
  ``estimator=ku depth.method=bilinear`` is the previous default (RANSAC-KU + ray GN).

Writes into the Hydra run dir: ``metrics.json`` (``rotation_error_deg`` and
``translation_error_m``, each ``{median, p90}`` over frames 1..T-1, for ours; the same for
``baseline`` and ``open3d``; ours' ratios ``ratio_to_baseline`` and ``ratio_to_open3d``; the
registration's fit and gate; for each, ``lever_arm``: the translation error explained as a
rotation about a point b), ``per_frame.csv`` and ``errors.png``; prints the table.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from kpservo.pipeline import relpose

relpose.register()


@hydra.main(version_base="1.3", config_path="../conf", config_name="relative_pose")
def main(cfg) -> None:
    conf: relpose.RelativePoseConf = OmegaConf.to_object(cfg)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    m = relpose.run_experiment(conf, out_dir)
    print(json.dumps({k: m[k] for k in ("rotation_error_deg", "translation_error_m")}, indent=1))
    if "ratio_to_baseline" in m:
        print("ratio to baseline:", json.dumps(m["ratio_to_baseline"]))
    print(relpose.format_table(m))
    print(f"wrote {out_dir}/metrics.json")


if __name__ == "__main__":
    main()
