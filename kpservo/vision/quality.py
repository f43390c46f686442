"""Per-frame RANSAC inliers and the tracking quality score n_in / (1 + r_in) (paper Sec. III-B).

r_in is in pixels. RANSAC-Kabsch works on 3-D points, so its residual is in metres; we reproject
instead: each inlier's reference point P_i is moved by the estimated pose and projected into
the current image, and r is its distance to the tracked/matched pixel uv_i. Depth noise then
enters only through P_i of the reference frame, and the score is comparable across cameras
at different distances, as a pixel residual should be.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kpservo.geometry.se3 import as_numpy
from kpservo.rgbd import Intrinsics
from kpservo.vision.camera import project


def _np_pose(pose) -> tuple[np.ndarray, np.ndarray]:
    """Pose(R, t) (JAX or NumPy) or a (4, 4) matrix -> (R (3, 3), t (3,)) float64."""
    if hasattr(pose, "R"):
        R, t = as_numpy(pose)
    else:
        T = np.asarray(pose, np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"pose must be a Pose or (4, 4), got {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"pose R/t must be (3, 3)/(3,), got {R.shape}/{t.shape}")
    return R, t


def reprojection_residual_px(
    pose, P_ref: np.ndarray, uv_cur: np.ndarray, intr: Intrinsics
) -> np.ndarray:
    """Pixel distance between π(R P + t) and the observed uv.

    pose: Pose or (4, 4), reference -> current camera. P_ref: (N, 3) metres. uv_cur: (N, 2)
    pixels. Returns (N,) float64 pixels; inf where the moved point is not in front of the
    camera (z ≤ 0).
    """
    R, t = _np_pose(pose)
    P = np.asarray(P_ref, np.float64)
    uv = np.asarray(uv_cur, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or uv.shape != (P.shape[0], 2):
        raise ValueError(f"P_ref must be (N, 3) and uv_cur (N, 2), got {P.shape}, {uv.shape}")
    Q = P @ R.T + t
    front = Q[:, 2] > 1e-9
    Qs = np.where(front[:, None], Q, np.array([0.0, 0.0, 1.0]))
    r = np.linalg.norm(project(Qs, intr) - uv, axis=1)
    return np.where(front, r, np.inf)


@dataclasses.dataclass(frozen=True)
class FrameQuality:
    """Quality of one frame's pose.

    Attributes:
        num_inliers: RANSAC inlier count n.
        residual_px: mean reprojection residual of the inliers r, pixels (nan when n = 0).
        score: n / (1 + r) (0 when n = 0).
    """

    num_inliers: int
    residual_px: float
    score: float


def frame_quality(
    pose, inliers: np.ndarray, P_ref: np.ndarray, uv_cur: np.ndarray, intr: Intrinsics
) -> FrameQuality:
    """Quality of one frame from its RANSAC result (pose, inliers (N,) bool)."""
    inl = np.asarray(inliers, bool)
    n = int(inl.sum())
    if n == 0:
        return FrameQuality(0, float("nan"), 0.0)
    r = float(np.mean(reprojection_residual_px(pose, P_ref[inl], uv_cur[inl], intr)))
    return FrameQuality(n, r, n / (1.0 + r))


def tracking_quality(num_inliers: np.ndarray, residual_px: np.ndarray) -> float:
    """Sequence score n̄_in / (1 + r̄_in): n̄ the mean inlier count over frames, r̄ the mean
    inlier residual (pixels) over the frames that have inliers (paper Sec. III-B, Table I).

    num_inliers: (T,); residual_px: (T,) (nan allowed where a frame has no inliers).
    """
    n = np.asarray(num_inliers, np.float64)
    r = np.asarray(residual_px, np.float64)
    if n.shape != r.shape or n.ndim != 1 or n.size == 0:
        raise ValueError(f"need two (T,) arrays with T >= 1, got {n.shape} and {r.shape}")
    has = (n > 0) & np.isfinite(r)
    if not has.any():
        return 0.0
    return float(n.mean() / (1.0 + r[has].mean()))
