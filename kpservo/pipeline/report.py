"""Write what a T-shape run produced: metrics.json, a per-step CSV, the paper's figures."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from kpservo.pipeline.loop import ServoResult
from kpservo.pipeline.tshape_run import TShapeRun
from kpservo.viz.figures import servo_error_plot, singular_value_plot


def _servo_metrics(res: ServoResult, final: dict) -> dict:
    # The true error at the end (``tshape_run.pose_error``): the RMS distance of the body's
    # top-face points to their goal positions, and the geodesic angle to the goal orientation;
    # not the batch engine's ``final_error_translation_m`` (the body origin's distance).
    return {
        "converged": bool(res.converged),
        "status": res.status,
        "steps": int(res.steps),
        "final_true_error": {
            "top_face_rms_m": float(final["translation_m"]),
            "rotation_deg": float(final["rotation_deg"]),
        },
    }


def identification_metrics(ident) -> dict:
    s = ident.space
    return {
        "dims": {"translation": int(s.d_t), "rotation": int(s.d_r)},
        "singular_values": {
            "translation_m": np.asarray(s.singular_values_t).tolist(),
            "rotation_rad": np.asarray(s.singular_values_r).tolist(),
        },
        "M": np.asarray(ident.M).tolist(),
        "fit": ident.fit,
        "num_keypoints": int(ident.uv0.shape[0]),
        "median_inliers": float(np.median(ident.num_inliers)),
        "pivot_m": np.asarray(s.pivot).tolist(),
        "timings_s": ident.timings,
    }


def run_metrics(run: TShapeRun) -> dict:
    """The documented metrics.json keys (SI units; angles in degrees)."""
    out = {"identification": identification_metrics(run.ident)}
    out["servo"] = _servo_metrics(run.servo, run.final_error)
    out["servo"]["median_step_compute_s"] = (
        float(np.median(run.servo.log["step_s"])) if run.servo.steps else None
    )
    if run.gt_servo is not None:
        out["gt_servo"] = _servo_metrics(run.gt_servo, run.gt_final_error)
    out["timings_s"] = run.timings
    return out


def write_run(run: TShapeRun, out_dir: str | Path) -> dict:
    """metrics.json, steps.csv, fig5_servo_error.png, fig7_singular_values.png -> metrics."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = run_metrics(run)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    log = run.servo.log
    with open(out_dir / "steps.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        d = 6
        w.writerow(["step"] + [f"q{i}" for i in range(d)] + [f"q_goal{i}" for i in range(d)]
                   + [f"u{i}" for i in range(log["u"].shape[1] if log["u"].ndim == 2 else 0)]
                   + ["est_error_t_m", "est_error_r_deg", "true_error_t_m", "true_error_r_deg",
                      "num_inliers", "pose_ok", "reacquired", "compute_s"])  # fmt: skip
        for k in range(run.servo.steps if log["q"].ndim == 2 else 0):
            if k >= log["q"].shape[0]:
                break
            row = [k + 1, *log["q"][k], *run.servo.goal, *log["u"][k]]
            row += [log["error_t_m"][k], log["error_r_deg"][k]]
            row += [log["true_error_t_m"][k], log["true_error_r_deg"][k]]
            row += [int(log["num_inliers"][k]), int(log["pose_ok"][k]), int(log["reacquired"][k])]
            row += [log["step_s"][k]]
            w.writerow(row)
    space = run.ident.space
    labels = [f"q_t{i + 1} [m]" for i in range(space.d_t)] + [
        f"q_r{i + 1} [rad]" for i in range(space.d_r)
    ]
    runs = {}
    if log["q"].ndim == 2 and len(log["q"]):
        runs["keypoints (RANSAC-KU)"] = (
            np.asarray(space.trim(log["q"])),
            np.asarray(space.trim(run.servo.goal)),
        )
    if run.gt_servo is not None and run.gt_servo.log["q"].ndim == 2:
        g = run.gt_servo
        runs["ground-truth poses"] = (
            np.asarray(space.trim(g.log["q"])),
            np.asarray(space.trim(g.goal)),
        )
    if runs:
        servo_error_plot(out_dir / "fig5_servo_error.png", runs, labels)
    singular_value_plot(
        out_dir / "fig7_singular_values.png", space.singular_values_t, space.singular_values_r
    )
    return metrics
