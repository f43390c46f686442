"""The relative-pose evaluation on one RGB-D window: load it, run the estimators on the same
frame pairs, score them against the window's reference poses, write the report.

Per frame k: ours (``make_estimator``: the configured matcher, the gated registration, the
reprojection or KU fit, direct with a chained fallback) and the fixed plain SIFT baseline
(``baseline_estimator``), each posing frame k against frame 0. metrics.json keys:
``rotation_error_deg`` / ``translation_error_m`` ({median, p90} over frames 1..T-1, ours),
``baseline`` (the same for it), ``ratio_to_baseline`` (ours over it), the registration's fit
and gate, ``lever_arm`` per estimator (``metrics.lever_arm``), counts and seconds.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from kpservo.pipeline.relpose.config import RelativePoseConf
from kpservo.pipeline.relpose.estimator import baseline_estimator, make_estimator
from kpservo.pipeline.relpose.metrics import evaluate, lever_arm, median_ratios, summary
from kpservo.pipeline.relpose.report import plot_errors, write_metrics, write_per_frame_csv
from kpservo.rgbd import RGBDFrame
from kpservo.vision.io import RGBDFolder, read_rgbd_folder

log = logging.getLogger("relative_pose")

BASELINE_DESCRIPTION = "SIFT + ratio 0.85 + nearest-pixel depth + 3-point RANSAC-Kabsch"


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
        base = baseline_estimator(folder).run(frames)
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
    out_dir.mkdir(parents=True, exist_ok=True)
    write_per_frame_csv(out_dir / "per_frame.csv", folder.ids, ours, errors)
    metrics["config"] = OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)
    write_metrics(out_dir / "metrics.json", metrics)
    if cfg.plot:
        plot_errors(out_dir / "errors.png", folder.ids, errors)
    return metrics
