"""Errors of estimated relative poses against a window's reference poses, and their summaries.

Every pose here is (4, 4) float64 mapping frame-0 camera points to frame-k camera points;
``results`` are the per-frame dicts of ``Estimator.run`` (only ``T`` is read).
"""

from __future__ import annotations

import numpy as np

from kpservo.geometry import so3


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error deg = angle of R_est R_gtᵀ, translation error m = ‖t_est − t_gt‖)."""
    angle = np.linalg.norm(so3.log_np(T_est[:3, :3] @ T_gt[:3, :3].T))
    return float(np.degrees(angle)), float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def evaluate(results: list[dict], refs: list[np.ndarray]) -> np.ndarray:
    """(T, 2) rotation (deg), translation (m) errors against the reference poses (frame k
    relative to frame 0); row 0 is the reference (0, 0)."""
    return np.array([pose_errors(r["T"], G) for r, G in zip(results, refs, strict=True)])


def summary(values: np.ndarray) -> dict:
    """{median, p90} of one error over frames."""
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90))}


def median_ratios(num: dict, den: dict) -> dict:
    """Ratios of two estimators' median errors: ``num`` over ``den``, each a metrics block with
    ``rotation_error_deg`` and ``translation_error_m`` summaries (< 1: ``num`` is better)."""
    return {
        "rotation_median": num["rotation_error_deg"]["median"]
        / max(den["rotation_error_deg"]["median"], 1e-12),
        "translation_median": num["translation_error_m"]["median"]
        / max(den["translation_error_m"]["median"], 1e-12),
    }


def lever_arm(results: list[dict], refs: list[np.ndarray]) -> dict:
    """Least-squares b in t_est,k − t_ref,k ≈ (I − R_ref,k) b over frames 1..T-1: the part of
    the translation error that a rotation about a point b (camera-s coordinates, metres) other
    than the camera centre explains, e.g. a rotation error of the estimate (or of the reference)
    about the scene it sees. Returns b, |b| and the median translation error before and after
    removing it (a diagnostic: nothing is corrected with it). refs: the reference poses of
    frames 0..T-1 relative to frame 0, (4, 4) each."""
    A = np.concatenate([np.eye(3) - G[:3, :3] for G in refs[1:]])
    y = np.concatenate(
        [r["T"][:3, 3] - G[:3, 3] for r, G in zip(results[1:], refs[1:], strict=True)]
    )
    b = np.linalg.lstsq(A, y, rcond=None)[0]
    before = np.linalg.norm(y.reshape(-1, 3), axis=1)
    after = np.linalg.norm((y - A @ b).reshape(-1, 3), axis=1)
    return {
        "b_m": [float(x) for x in b],
        "norm_m": float(np.linalg.norm(b)),
        "translation_median_m": float(np.median(before)),
        "translation_median_without_m": float(np.median(after)),
    }
