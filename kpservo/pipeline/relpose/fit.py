"""One pose fit between two frames' matched keypoints, NumPy in, NumPy out.

- ``fit_pose``: RANSAC-Kabsch (``geometry.ransac_kabsch``) between two back-projected sets;
- ``fit_pose_reprojection``: the 2D-3D fit (``geometry.reprojection.estimate_pose_reprojection``);
- ``refine_pose_ray``: ray-aware Gauss–Newton after ``fit_pose`` (float64 NumPy).

The jitted fits take inputs padded to a multiple of ``_PAD`` rows, so a changing number of
matches compiles a few programs, not one a frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.geometry import Pose, ransac_kabsch
from kpservo.geometry.reprojection import ReprojectionNoise, estimate_pose_reprojection
from kpservo.pipeline.relpose.config import RansacConf, RefineConf, ReprojectionConf
from kpservo.rgbd import Intrinsics

_PAD = 256  # matches are padded to a multiple of this so RANSAC compiles for few shapes


def _padded_rows(n: int) -> int:
    return max(_PAD, -(-n // _PAD) * _PAD)


def _as_matrix(pose) -> np.ndarray:
    """A jitted result's pose -> (4, 4) float64."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(pose.R, np.float64)
    T[:3, 3] = np.asarray(pose.t, np.float64)
    return T


@jax.jit(static_argnames=("num_hypotheses", "lo_iterations", "min_inliers"))
def _ransac(key, P, Q, valid, threshold, *, num_hypotheses, lo_iterations, min_inliers):
    return ransac_kabsch(
        key,
        P,
        Q,
        valid,
        num_hypotheses=num_hypotheses,
        threshold=threshold,
        lo_iterations=lo_iterations,
        min_inliers=min_inliers,
    )


def fit_pose(key, P: np.ndarray, Q: np.ndarray, valid: np.ndarray, rc: RansacConf):
    """RANSAC-Kabsch on padded arrays -> (T (4, 4) float64 mapping P to Q, inliers (N,), ok).

    P, Q: (N, 3) metres; valid: (N,) bool (both points have depth)."""
    n = P.shape[0]
    m = _padded_rows(n)
    Pp = np.zeros((m, 3), np.float32)
    Qp = np.zeros((m, 3), np.float32)
    vp = np.zeros(m, bool)
    Pp[:n], Qp[:n], vp[:n] = P, Q, valid
    res = _ransac(
        key,
        jnp.asarray(Pp),
        jnp.asarray(Qp),
        jnp.asarray(vp),
        rc.threshold_m,
        num_hypotheses=rc.num_hypotheses,
        lo_iterations=rc.lo_iterations,
        min_inliers=rc.min_inliers,
    )
    return _as_matrix(res.pose), np.asarray(res.inliers)[:n], bool(res.ok)


_STATIC = ("num_hypotheses", "lo_iterations", "min_inliers", "iterations")
_STATIC += ("prior_adapt_center", "depth_model")


@jax.jit(static_argnames=_STATIC)
def _reprojection(
    key, P, uv, z, valid, intr, prev_R, prev_t, prev_ok, noise, threshold, inlier_px, adapt,
    **static,
):  # fmt: skip
    # adapt: None (the plain fit) or (prior_adapt, prior_probe_rel), traced: one program for
    # every value
    a, probe = (None, 0.0) if adapt is None else adapt
    return estimate_pose_reprojection(
        key, P, uv, z, valid, intr, Pose(prev_R, prev_t), prev_ok, noise=noise,
        threshold=threshold, inlier_px=inlier_px, prior_adapt=a, prior_probe_rel=probe,
        **static,
    )  # fmt: skip


def fit_pose_reprojection(
    key,
    P_ref: np.ndarray,
    uv: np.ndarray,
    z: np.ndarray,
    valid: np.ndarray,
    intr: Intrinsics,
    prev: np.ndarray | None,
    rc: RansacConf,
    pc: ReprojectionConf,
    shift_px: np.ndarray | None = None,
):
    """estimate_pose_reprojection on padded arrays.

    P_ref: (N, 3) metres, 3D points of frame s; uv: (N, 2) pixels, their keypoints in frame k;
    z: (N,) metres, frame k's depth at uv (0 = none: the match still counts in the pixel fit);
    valid: (N,) bool (P_ref has depth); prev: (4, 4) an extra start, or None; shift_px: (N,)
    each match's image shift between the frames, pixels (``pc.prior_shift_px`` > 0: the prior's
    σ of that match is ``pc.prior_sigma_rel · (1 + shift / pc.prior_shift_px)``).
    Returns (T (4, 4) float64 mapping frame-s points into frame k, inliers (N,), ok)."""
    n = P_ref.shape[0]
    m = _padded_rows(n)
    Pp = np.zeros((m, 3), np.float32)
    uvp = np.zeros((m, 2), np.float32)
    zp = np.zeros(m, np.float32)
    vp = np.zeros(m, bool)
    Pp[:n], uvp[:n], zp[:n], vp[:n] = P_ref, uv, z, valid
    T0 = np.eye(4) if prev is None else prev
    # The depth prior's σ/z (the cap of estimate_pose_reprojection's residual rule): one value,
    # or one per match (its (N,) broadcasts against the points' depths).
    prior = np.full(m, pc.prior_sigma_rel, np.float32)
    if pc.prior_shift_px > 0 and shift_px is not None:
        prior[:n] *= 1.0 + np.nan_to_num(np.asarray(shift_px), nan=0.0) / pc.prior_shift_px
    noise = ReprojectionNoise(
        jnp.float32(pc.sigma_px), jnp.asarray(prior), jnp.float32(pc.cauchy_px)
    )
    adapt = None
    if pc.prior_adapt > 0 or pc.depth_model != "none":
        adapt = (jnp.float32(pc.prior_adapt), jnp.float32(pc.prior_probe_rel))
    res = _reprojection(
        key, jnp.asarray(Pp), jnp.asarray(uvp), jnp.asarray(zp), jnp.asarray(vp),
        jnp.asarray([intr.fx, intr.fy, intr.cx, intr.cy], jnp.float32),
        jnp.asarray(T0[:3, :3], jnp.float32), jnp.asarray(T0[:3, 3], jnp.float32),
        jnp.asarray(prev is not None),
        noise,
        jnp.float32(rc.threshold_m), jnp.float32(pc.inlier_px), adapt,
        num_hypotheses=rc.num_hypotheses, lo_iterations=rc.lo_iterations,
        min_inliers=rc.min_inliers, iterations=pc.iterations,
        prior_adapt_center=pc.prior_adapt_center, depth_model=pc.depth_model,
    )  # fmt: skip
    return _as_matrix(res.pose), np.asarray(res.inliers)[:n], bool(res.ok)


def _hat(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack(
        [
            np.stack([z, -v[:, 2], v[:, 1]], 1),
            np.stack([v[:, 2], z, -v[:, 0]], 1),
            np.stack([-v[:, 1], v[:, 0], z], 1),
        ],
        axis=1,
    )


def point_covariance(X: np.ndarray, fx: float, sigma_px: float, depth_k: float) -> np.ndarray:
    """(N, 3) back-projected points -> (N, 3, 3) covariances: σ_l = z σ_px / f across the ray,
    σ_r = √(σ_l² + (k z²)²) along it (depth noise grows as z², Khoshelham & Elberink 2012)."""
    z = X[:, 2]
    ray = X / np.linalg.norm(X, axis=1, keepdims=True)
    var_l = (z * sigma_px / fx) ** 2
    var_r = var_l + (depth_k * z * z) ** 2
    return var_l[:, None, None] * np.eye(3) + (var_r - var_l)[:, None, None] * (
        ray[:, :, None] * ray[:, None, :]
    )


def refine_pose_ray(
    T: np.ndarray, P: np.ndarray, Q: np.ndarray, fx: float, rc: RefineConf
) -> np.ndarray:
    """Ray-aware refinement of T (P -> Q): Gauss–Newton on Σ_i ρ(r_iᵀ S_i⁻¹ r_i) with
    r_i = q_i − (R p_i + t), S_i = C(q_i) + R C(p_i) Rᵀ and ρ Huber. Depth noise is far larger
    along the ray than across it; plain Kabsch weighs both alike and lets the far, noisy
    points pull the pose (scripts/bench_geometry.py, section "refine": 0.41° -> 0.07° median
    about the plane normal).
    P, Q: (N, 3) float64 metres (inliers); returns (4, 4)."""
    if len(P) < 3:
        return T
    from scipy.spatial.transform import Rotation

    R, t = T[:3, :3].copy(), T[:3, 3].copy()
    CP = point_covariance(P, fx, rc.sigma_px, rc.depth_k)
    CQ = point_covariance(Q, fx, rc.sigma_px, rc.depth_k)
    for _ in range(rc.iterations):
        W = np.linalg.inv(CQ + R @ CP @ R.T)
        RP = P @ R.T
        r = Q - (RP + t)
        J = np.concatenate([-_hat(RP), np.broadcast_to(np.eye(3), (len(P), 3, 3))], axis=2)
        m = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", r, W, r), 1e-300))
        h = np.where(m < rc.huber, 1.0, rc.huber / m)
        JW = np.einsum("n,nki,nkl->nil", h, J, W)
        dx = np.linalg.solve(np.einsum("nil,nlj->ij", JW, J), np.einsum("nil,nl->i", JW, r))
        R = Rotation.from_rotvec(dx[:3]).as_matrix() @ R  # left perturbation: R p -> exp(δ) R p
        t = t + dx[3:]
        if np.linalg.norm(dx) < 1e-10:
            break
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out if np.all(np.isfinite(out)) else T
