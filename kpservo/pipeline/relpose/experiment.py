"""The relative-pose evaluation on one RGB-D window: load it, run the estimators on the same
frame pairs, score them against the window's reference poses, write the report.

Per frame k: ours (``make_estimator``: the configured matcher, the gated registration, the
reprojection or KU fit, direct with a chained fallback), the fixed plain SIFT baseline
(``baseline_estimator``) and, where open3d is installed, Open3D's hybrid RGB-D odometry
(``Open3DOdometry``), each posing frame k against frame 0. metrics.json keys:
``rotation_error_deg`` / ``translation_error_m`` ({median, p90} over frames 1..T-1, ours),
``baseline`` and ``open3d`` (the same for each, or ``{"available": false, "reason"}``),
``ratio_to_baseline`` / ``ratio_to_open3d`` (ours over it), the registration's fit and gate,
``lever_arm`` per estimator (``metrics.lever_arm``), counts and seconds.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from kpservo.pipeline.relpose.config import RelativePoseConf
from kpservo.pipeline.relpose.estimator import baseline_estimator, make_estimator
from kpservo.pipeline.relpose.metrics import evaluate, lever_arm, median_ratios, summary
from kpservo.pipeline.relpose.open3d_odometry import Open3DOdometry, import_open3d
from kpservo.pipeline.relpose.report import plot_errors, write_metrics, write_per_frame_csv
from kpservo.rgbd import RGBDFrame
from kpservo.vision.camera import DepthRegistration
from kpservo.vision.io import RGBDFolder, read_rgbd_folder

log = logging.getLogger("relative_pose")

BASELINE_DESCRIPTION = "SIFT + ratio 0.85 + nearest-pixel depth + 3-point RANSAC-Kabsch"
OPEN3D_DESCRIPTION = (
    "open3d.pipelines.odometry.compute_rgbd_odometry, RGBDOdometryJacobianFromHybridTerm, "
    "frame 0 -> frame k"
)


def load_window(cfg: RelativePoseConf) -> tuple[RGBDFolder, list[RGBDFrame], list[np.ndarray]]:
    """The window ``cfg`` names -> (folder, its frames, the reference pose of each frame
    relative to frame 0, (4, 4) float64). At least two frames, every one with a pose."""
    folder = read_rgbd_folder(
        cfg.data_dir,
        depth_scale=cfg.depth_scale,
        first=cfg.first,
        last=cfg.last,
        stride=cfg.stride,
        require_poses=True,
    )
    if len(folder) < 2:
        raise ValueError(f"need at least 2 frames, got {len(folder)} in {folder.root}")
    frames = [folder.frame(k) for k in range(len(folder))]
    refs = [folder.relative_pose(k, 0) for k in range(len(folder))]
    return folder, frames, refs


def _block(results, err: np.ndarray, refs, seconds: float, *, inliers: bool = True) -> dict:
    """metrics.json's entry of one other estimator (inliers: it counts them)."""
    out = {"rotation_error_deg": summary(err[1:, 0]), "translation_error_m": summary(err[1:, 1])}
    if inliers:
        out["mean_inliers"] = float(np.mean([r["num_inliers"] for r in results[1:]]))
    return {**out, "lever_arm": lever_arm(results, refs), "seconds": seconds}


def run_open3d(cfg: RelativePoseConf, folder, frames, refs, registration):
    """Open3D's odometry on the window -> (metrics block, (T, 2) errors or None)."""
    oc = cfg.open3d
    o3d, reason = import_open3d()
    if o3d is None:
        log.warning("open3d: not run: %s", reason)
        return {"available": False, "reason": reason}, None
    if not oc.enabled:
        return {"available": True, "ran": False, "reason": "open3d.enabled=false"}, None
    reg = registration if oc.registered else DepthRegistration()
    odo = Open3DOdometry(
        o3d,
        reg.colour_intrinsics(folder.intrinsics),
        oc,
        min_depth=cfg.depth.min_depth,
        max_depth=cfg.depth.max_depth,
        registration=reg,
        depth_intrinsics=folder.intrinsics,
    )
    t0 = time.perf_counter()
    results = odo.run(frames)
    err = evaluate(results, refs)
    block = {
        "available": True,
        "version": str(o3d.__version__),
        "description": OPEN3D_DESCRIPTION,
        "registered": bool(oc.registered),
        **_block(results, err, refs, time.perf_counter() - t0, inliers=False),
        "failed_frames": int(sum(not r["ok"] for r in results[1:])),
    }
    return block, err


def run_experiment(cfg: RelativePoseConf, out_dir: Path) -> dict:
    """Run the estimators on the window ``cfg.data_dir`` and write metrics.json, per_frame.csv
    and (``cfg.plot``) errors.png into out_dir -> the metrics (keys in the module docstring)."""
    from omegaconf import OmegaConf

    folder, frames, refs = load_window(cfg)
    t0 = time.perf_counter()
    est, reg_info = make_estimator(cfg, folder, frames)
    ours = est.run(frames)
    t_ours = time.perf_counter() - t0
    err = evaluate(ours, refs)
    errors = {"ours": err}
    metrics = {
        "rotation_error_deg": summary(err[1:, 0]),
        "translation_error_m": summary(err[1:, 1]),
        "num_frames": len(frames),
        "frame_ids": [folder.ids[0], folder.ids[-1]],
        "stride": cfg.stride,
        "failed_frames": int(sum(not r["ok"] for r in ours[1:])),
        "chained_frames": int(sum(r["chained"] for r in ours[1:])),
        "mean_inliers": float(np.mean([r["num_inliers"] for r in ours[1:]])),
        "registration": reg_info,
        "lever_arm": lever_arm(ours, refs),
        "seconds": t_ours,
    }
    log.info(
        "ours: rot %s deg, trans %s m",
        metrics["rotation_error_deg"],
        metrics["translation_error_m"],
    )
    if cfg.baseline:
        t0 = time.perf_counter()
        base = baseline_estimator(folder, cfg.lens).run(frames)
        errors["baseline"] = evaluate(base, refs)
        metrics["baseline"] = {
            "description": BASELINE_DESCRIPTION,
            **_block(base, errors["baseline"], refs, time.perf_counter() - t0),
        }
        metrics["ratio_to_baseline"] = median_ratios(metrics, metrics["baseline"])
        log.info(
            "baseline: rot %s deg, trans %s m; ratios %s",
            metrics["baseline"]["rotation_error_deg"],
            metrics["baseline"]["translation_error_m"],
            metrics["ratio_to_baseline"],
        )
    metrics["open3d"], o3d_err = run_open3d(cfg, folder, frames, refs, est.registration)
    if o3d_err is not None:
        errors["open3d"] = o3d_err
        metrics["ratio_to_open3d"] = median_ratios(metrics, metrics["open3d"])
        if "baseline" in metrics:
            metrics["open3d"]["ratio_to_baseline"] = median_ratios(
                metrics["open3d"], metrics["baseline"]
            )
        log.info(
            "open3d: rot %s deg, trans %s m; ours / open3d %s",
            metrics["open3d"]["rotation_error_deg"],
            metrics["open3d"]["translation_error_m"],
            metrics["ratio_to_open3d"],
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    write_per_frame_csv(out_dir / "per_frame.csv", folder.ids, ours, errors)
    metrics["config"] = OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)
    write_metrics(out_dir / "metrics.json", metrics)
    if cfg.plot:
        plot_errors(out_dir / "errors.png", folder.ids, errors)
    return metrics
