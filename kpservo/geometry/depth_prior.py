"""How far the current depth agrees with a fitted pose: the data-driven depth prior.

A 2D–3D fit (``geometry.reprojection``) weighs the current depth z_i against the depth the pose
predicts, Z_i = (R p_i + t)_z. A fixed prior σ assumes the sensor is as consistent on every
frame as on the one it was set on. Where depth and colour were not taken at the same instant
(TUM's Kinect: up to 20 ms apart, the camera turning at 40°/s) or the depth error varies over
the image, the relative residuals e_i = (Z_i − z_i) / z_i at the inliers are systematically
off zero, and a strong prior then pulls the translation along the rays to follow the depth.

- ``relative_depth_residuals``: e_i at a pose, and where it is defined;
- ``robust_scale``: 1.4826 · median |e| (about zero: ``"abs"``, so a bias counts) or about
  the median (``"mad"``: the spread alone);
- ``depth_nuisance``: a per-frame correction z' = z (1 + s) (``"scale"``) or
  z (1 + s + a x_n + b y_n) (``"affine"``; x_n, y_n the normalised image coordinates: to
  first order what a small rotation between the depth and the colour exposure does to the
  z-depth, ΔZ/Z = ω_y x_n − ω_x y_n), fitted to e at the inliers (trimmed least squares).

All JAX, jit- and vmap-safe, one frame at a time (vmap over frames where called).
"""

from __future__ import annotations

import jax.numpy as jnp

from kpservo.geometry.se3 import Pose
from kpservo.geometry.smallmat import rows_times

MAD_TO_SIGMA = 1.4826  # σ of a normal distribution / its median absolute deviation
_TRIM = 3.0  # depth_nuisance: residuals beyond this many robust σ of the median are left out


def relative_depth_residuals(
    P: jnp.ndarray, z: jnp.ndarray, mask: jnp.ndarray, pose: Pose
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """-> (e (N,) = (Z − z) / z, 0 where undefined; defined (N,) bool).

    P: (N, 3) reference points, metres; z: (N,) measured current depth, metres (≤ 0 = none);
    mask: (N,) bool, the rows to use (the inliers); pose: maps P into the current camera."""
    Z = (rows_times(P, pose.R) + pose.t)[:, 2]
    ok = mask & (z > 0) & (Z > 0) & jnp.isfinite(Z)
    e = jnp.where(ok, (Z - z) / jnp.where(ok, z, 1.0), 0.0)
    return e, ok


def _masked_median(x: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    m = jnp.nanmedian(jnp.where(mask, x, jnp.nan))
    return jnp.where(jnp.isfinite(m), m, 0.0)


def robust_scale(e: jnp.ndarray, mask: jnp.ndarray, center: str = "abs") -> jnp.ndarray:
    """() robust σ of e over mask: 1.4826 · median |e − c| with c = 0 (``"abs"``) or the
    median (``"mad"``); 0 where mask is empty. center is static."""
    if center not in ("abs", "mad"):
        raise ValueError(f"center must be 'abs' or 'mad', got {center!r}")
    c = _masked_median(e, mask) if center == "mad" else 0.0
    return MAD_TO_SIGMA * _masked_median(jnp.abs(e - c), mask)


def depth_nuisance(
    e: jnp.ndarray, mask: jnp.ndarray, xy_n: jnp.ndarray, model: str = "scale"
) -> jnp.ndarray:
    """(N,) the fitted relative correction f_i, so that z_i (1 + f_i) is the depth the pose
    predicts (e ≈ f): the median of e (``"scale"``) or a trimmed least-squares plane in the
    normalised coordinates xy_n (N, 2) (``"affine"``); 0 where mask is empty. model is static."""
    if model not in ("scale", "affine"):
        raise ValueError(f"model must be 'scale' or 'affine', got {model!r}")
    med = _masked_median(e, mask)
    if model == "scale":
        return jnp.full(e.shape, med, e.dtype)
    spread = MAD_TO_SIGMA * _masked_median(jnp.abs(e - med), mask)
    w = (mask & (jnp.abs(e - med) <= _TRIM * spread + 1e-12)).astype(e.dtype)
    B = jnp.stack([jnp.ones_like(e), xy_n[:, 0], xy_n[:, 1]], axis=1)  # (N, 3)
    A = jnp.einsum("n,ni,nj->ij", w, B, B) + 1e-9 * jnp.eye(3, dtype=e.dtype)
    coef = jnp.linalg.solve(A, jnp.einsum("n,ni,n->i", w, B, e))
    coef = jnp.where(jnp.sum(w) >= 6, coef, jnp.array([med, 0.0, 0.0], e.dtype))
    return B @ coef
