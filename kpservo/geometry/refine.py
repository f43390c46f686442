"""Ray-aware pose refinement: Gauss–Newton on SE(3) with anisotropic, ray-aligned noise.

Back-projected RGB-D points are noisy mostly ALONG their viewing ray (depth σ = c·z, e.g. 2 cm
at 1 m for c = 2 %) and little across it (a pixel σ of 0.3 px is ~0.5 mm at 1 m, f = 600 px).
Plain Kabsch–Umeyama weighs all three axes alike, so on a tilted plane the ray noise leaks into
in-plane motion (rotation about the plane normal). Here each residual e_i = q_i − (R p_i + t)
gets the covariance

    Σ_i = Σ_Q,i + R Σ_P,i Rᵀ,   Σ_X = σ_∥² d dᵀ + σ_⊥² (I − d dᵀ)

(d the unit ray of the point, σ_∥ = c·‖x‖ because δrange = δz·‖x‖/z, σ_⊥ = σ_px·z / f), and a
fixed number of Gauss–Newton steps minimise Σ e_iᵀ Σ_i⁻¹ e_i (Σ_i re-evaluated at each step:
iteratively reweighted). Start from the Kabsch (or RANSAC) pose; keep plain KU as the baseline.

Update on the left: R ← exp(δω) R, t ← t + δν, so ∂e/∂[δω; δν] = [[R p]×, −I].
(The weighting is the anisotropic "generalised Procrustes" of e.g. L. Maier-Hein et al.,
"Convergent iterative closest-point algorithm to accommodate anisotropic and inhomogenous
localization error", IEEE TPAMI 34(8), 2012; the Σ_Q + R Σ_P Rᵀ form is their eq. 9.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass
from kpservo.geometry import so3
from kpservo.geometry.se3 import Pose

_HIGHEST = jax.lax.Precision.HIGHEST  # GPU float32 matmuls default to TF32 (~1e-3)


def _mm(a, b):
    return jnp.matmul(a, b, precision=_HIGHEST)


@pytree_dataclass
class RayNoise:
    """Noise model of back-projected RGB-D points (camera at the origin, OpenCV frame).

    Attributes:
        depth_rel: () depth σ as a fraction of z (0.02 = 2 %).
        pixel_sigma: () pixel σ of the keypoint position, pixels.
        focal_px: () focal length, pixels (use (fx + fy) / 2).
        floor_m: () metres added in quadrature to both σ, keeping Σ invertible (1e-4).
    """

    depth_rel: jnp.ndarray | float = 0.02
    pixel_sigma: jnp.ndarray | float = 0.3
    focal_px: jnp.ndarray | float = 600.0
    floor_m: jnp.ndarray | float = 1e-4


def ray_covariances(
    X: jnp.ndarray, noise: RayNoise
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Per-point covariance parameters of back-projected points.

    X: (N, 3) metres, camera frame -> (d (N, 3) unit rays, var_along (N,), var_across (N,)) m²,
    Σ_i = var_along d dᵀ + var_across (I − d dᵀ).
    """
    assert X.ndim == 2 and X.shape[1] == 3, X.shape
    r2 = jnp.sum(X * X, axis=1)
    good = r2 > 0
    r = jnp.sqrt(jnp.where(good, r2, 1.0))
    d = jnp.where(good[:, None], X / r[:, None], jnp.array([0.0, 0.0, 1.0], X.dtype))
    z = jnp.abs(X[:, 2])
    floor2 = jnp.asarray(noise.floor_m, X.dtype) ** 2
    var_along = (jnp.asarray(noise.depth_rel, X.dtype) * r) ** 2 + floor2
    var_across = (jnp.asarray(noise.pixel_sigma, X.dtype) * z / noise.focal_px) ** 2 + floor2
    return d, var_along, var_across


def _inv3_sym(S: jnp.ndarray) -> jnp.ndarray:
    """Inverse of SPD 3×3 matrices by the adjugate (branch-free, fuses). S: (..., 3, 3)."""
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    e, f, i = S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]
    A = e * i - f * f
    B = c * f - b * i
    C = b * f - c * e
    E = a * i - c * c
    F = b * c - a * f
    I = a * e - b * b
    det = a * A + b * B + c * C
    det = jnp.where(det > 0, det, 1.0)
    adj = jnp.stack(
        [jnp.stack([A, B, C], -1), jnp.stack([B, E, F], -1), jnp.stack([C, F, I], -1)], -2
    )
    return adj / det[..., None, None]


def refine_pose_ray_aware(
    P: jnp.ndarray,
    Q: jnp.ndarray,
    mask: jnp.ndarray,
    init: Pose,
    noise: RayNoise,
    *,
    iterations: int = 5,
    damping: float = 1e-6,
) -> Pose:
    """Refine ``q ≈ R p + t`` by weighted Gauss–Newton with ray-aligned covariances.

    Args:
        P: (N, 3) float, metres: back-projected points of the reference frame (camera frame).
        Q: (N, 3) float, metres: corresponding points of the current frame (camera frame).
        mask: (N,) bool or float weights: which correspondences to use (RANSAC inliers).
            Masked-out rows may hold NaN.
        init: starting pose (e.g. ``RansacResult.pose``).
        noise: ``RayNoise`` of both frames (same camera).
        iterations: static number of Gauss–Newton steps.
        damping: Levenberg term relative to the normal matrix's mean diagonal; keeps the
            solve finite when fewer than 3 points are used (the pose then barely moves).

    Returns:
        The refined Pose (finite; ``init`` when nothing is usable).
    """
    P = jnp.asarray(P)
    Q = jnp.asarray(Q)
    if P.ndim != 2 or P.shape[1] != 3 or Q.shape != P.shape:
        raise ValueError(f"P and Q must both be (N, 3), got {P.shape} and {Q.shape}")
    mask = jnp.asarray(mask)
    if mask.shape != (P.shape[0],):
        raise ValueError(f"mask must be ({P.shape[0]},), got {mask.shape}")
    dtype = jnp.result_type(P.dtype, Q.dtype, jnp.float32)
    w = mask.astype(dtype)
    use = (w > 0) & jnp.all(jnp.isfinite(P), axis=1) & jnp.all(jnp.isfinite(Q), axis=1)
    w = jnp.where(use, w, 0.0)
    P = jnp.where(use[:, None], P.astype(dtype), jnp.array([0.0, 0.0, 1.0], dtype))
    Q = jnp.where(use[:, None], Q.astype(dtype), jnp.array([0.0, 0.0, 1.0], dtype))

    dP, aP, cP = ray_covariances(P, noise)
    dQ, aQ, cQ = ray_covariances(Q, noise)
    eye = jnp.eye(3, dtype=dtype)
    Sigma_P = cP[:, None, None] * eye + (aP - cP)[:, None, None] * dP[:, :, None] * dP[:, None, :]
    Sigma_Q = cQ[:, None, None] * eye + (aQ - cQ)[:, None, None] * dQ[:, :, None] * dQ[:, None, :]
    w_sum = jnp.maximum(jnp.sum(w), 1e-12)
    eye_n = jnp.broadcast_to(eye, (P.shape[0], 3, 3))

    def step(_, pose):
        R, t = pose.R, pose.t
        X = _mm(P, R.T) + t  # predicted current points
        e = Q - X  # (N, 3)
        Sigma = Sigma_Q + jnp.einsum("ab,nbc,dc->nad", R, Sigma_P, R, precision=_HIGHEST)
        W = _inv3_sym(Sigma) * w[:, None, None]  # (N, 3, 3) = w Σ⁻¹
        # Perturb about the centroid c of the predictions (better-conditioned 6×6 system):
        # x ↦ exp(δω) (x − c) + c + δν, so ∂e/∂[δω; δν] = [[x − c]×, −I].
        c = jnp.sum(X * w[:, None], axis=0) / w_sum
        J = jnp.concatenate([jax.vmap(so3.hat)(X - c), -eye_n], axis=2)  # (N, 3, 6)
        JW = jnp.einsum("nai,nab->nib", J, W, precision=_HIGHEST)  # (N, 6, 3)
        A = jnp.einsum("nib,nbj->ij", JW, J, precision=_HIGHEST)
        g = jnp.einsum("nib,nb->i", JW, e, precision=_HIGHEST)
        lam = damping * jnp.trace(A) / 6.0 + 1e-30
        delta = jnp.linalg.solve(A + lam * jnp.eye(6, dtype=dtype), -g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
        dR = so3.exp(delta[:3])
        return Pose(_mm(dR, R), _mm(dR, t - c) + c + delta[3:])

    pose = jax.lax.fori_loop(0, int(iterations), step, init)
    finite = jnp.all(jnp.isfinite(pose.R)) & jnp.all(jnp.isfinite(pose.t))
    return Pose(jnp.where(finite, pose.R, init.R), jnp.where(finite, pose.t, init.t))
