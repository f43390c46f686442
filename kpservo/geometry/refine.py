"""Ray-aware pose refinement: Gauss–Newton on SE(3) with anisotropic, ray-aligned noise.

Back-projected RGB-D points are noisy mostly ALONG their viewing ray (depth σ = c·z, e.g. 2 cm
at 1 m for c = 2 %) and little across it (a pixel σ of 0.3 px is ~0.5 mm at 1 m, f = 600 px).
Plain Kabsch–Umeyama weighs all three axes alike, so on a tilted plane the ray noise leaks into
in-plane motion (rotation about the plane normal). Here each residual e_i = q_i − (R p_i + t)
gets the covariance

    Σ_i(R) = Σ_Q,i + R Σ_P,i Rᵀ,   Σ_X = σ_∥² d dᵀ + σ_⊥² (I − d dᵀ)

(d the unit ray of the point, σ_∥ = c·‖x‖ because δrange = δz·‖x‖/z, σ_⊥ = σ_px·z / f), and a
fixed number of Gauss–Newton (Levenberg–Marquardt) steps minimise Σ ‖L_i(R)⁻¹ e_i‖², with
L_i L_iᵀ = Σ_i(R) (closed-form 3×3 Cholesky), differentiating THROUGH L_i(R). Why not plain
iteratively reweighted LS (Σ_i frozen per step): with 40:1 anisotropy a 0.4° error in R turns
the 2 cm ray noise of P by ~0.14 mm, a third of σ_⊥, so the frozen-Σ fixed point stays far
from the minimum. Measured on the tilted plane (30°, 2 %, 0.3 px, 150 points): frozen-Σ IRLS
left the rotation about the normal at KU's level (0.42° median), the full cost gave ~0.05°
(scripts/bench_geometry.py, section refine).

Update on the left about the centroid c of the predictions:
x ↦ exp(δω)(x − c) + c + δν for x = R p + t; Jacobians by forward-mode autodiff (6 columns).
Start from the Kabsch (or RANSAC) pose; plain KU stays the paper's baseline.
(Anisotropic weighting of rigid registration: e.g. L. Maier-Hein et al., "Convergent iterative
closest-point algorithm to accommodate anisotropic and inhomogenous localization error",
IEEE TPAMI 34(8), 2012.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass
from kpservo.geometry import so3
from kpservo.geometry.kabsch import usable
from kpservo.geometry.se3 import Pose
from kpservo.geometry.smallmat import spd_solve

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


def _chol_solve3(S: jnp.ndarray, e: jnp.ndarray) -> jnp.ndarray:
    """L⁻¹ e with L L ᵀ = S (closed-form 3×3 Cholesky, branch-free). S: (N, 3, 3), e: (N, 3)."""
    a, b, c = S[:, 0, 0], S[:, 1, 0], S[:, 2, 0]
    d, f, g = S[:, 1, 1], S[:, 2, 1], S[:, 2, 2]
    l11 = jnp.sqrt(a)
    l21 = b / l11
    l31 = c / l11
    l22 = jnp.sqrt(d - l21 * l21)
    l32 = (f - l21 * l31) / l22
    l33 = jnp.sqrt(g - l31 * l31 - l32 * l32)
    y1 = e[:, 0] / l11
    y2 = (e[:, 1] - l21 * y1) / l22
    y3 = (e[:, 2] - l31 * y1 - l32 * y2) / l33
    return jnp.stack([y1, y2, y3], axis=1)


def marquardt_solve(A: jnp.ndarray, g: jnp.ndarray, lam) -> jnp.ndarray:
    """The damped Gauss–Newton step δ (6,) of normal equations A (6, 6) = JᵀJ, g (6,) = Jᵀr.

    Marquardt's scaling: damp and solve where JᵀJ has a unit diagonal. One λ·mean(diag A) for
    all six mixes rad² with m²: for scenes far from 1 m it froze rotation (1e-3 m) or
    translation (1e3 m) and the refinement stopped short (0.03 rad left at 1e-4 m). The solve
    is the unrolled LDLᵀ of ``smallmat.spd_solve`` (no library call). A non-finite step is
    returned as 0 (the caller's cost test then rejects it).
    """
    dtype = A.dtype
    diag = jnp.diagonal(A)
    s = jax.lax.rsqrt(jnp.maximum(diag, 1e-12 * jnp.max(diag) + 1e-30))
    A_s = A * s[:, None] * s[None, :] + lam * jnp.eye(6, dtype=dtype)
    delta = s * spd_solve(A_s, -g * s)
    return jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)


def marquardt_step(r_of, lam, dtype) -> jnp.ndarray:
    """One damped Gauss–Newton step δ (6,) of the residual function ``r_of(δ) -> (K,)`` at 0:
    Jacobian by forward-mode autodiff (6 columns), normal equations at HIGHEST precision, then
    ``marquardt_solve``."""
    zero = jnp.zeros(6, dtype)
    r, J = r_of(zero), jax.jacfwd(r_of)(zero)  # (K,), (K, 6)
    A = jnp.einsum("ki,kj->ij", J, J, precision=_HIGHEST)
    g = jnp.einsum("ki,k->i", J, r, precision=_HIGHEST)
    return marquardt_solve(A, g, lam)


def refine_pose_ray_aware(
    P: jnp.ndarray,
    Q: jnp.ndarray,
    mask: jnp.ndarray,
    init: Pose,
    noise: RayNoise,
    *,
    iterations: int = 8,
    damping: float = 1e-4,
) -> Pose:
    """Refine ``q ≈ R p + t`` by weighted Gauss–Newton with ray-aligned covariances.

    Args:
        P: (N, 3) float, metres: back-projected points of the reference frame (camera frame).
        Q: (N, 3) float, metres: corresponding points of the current frame (camera frame).
        mask: (N,) bool or float weights: which correspondences to use (RANSAC inliers).
            Masked-out rows (weight 0, negative or not finite) may hold NaN.
        init: starting pose (e.g. ``RansacResult.pose``).
        noise: ``RayNoise`` of both frames (same camera).
        iterations: static number of Levenberg–Marquardt-guarded Gauss–Newton steps.
        damping: initial Levenberg term relative to the normal matrix's diagonal (÷3.3
            after a step that lowers the cost, ×10 after one that does not); keeps the solve
            finite when fewer than 3 points are used (the pose then barely moves).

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
    use = usable(w, P, Q)
    w = jnp.where(use, w, 0.0)
    P = jnp.where(use[:, None], P.astype(dtype), jnp.array([0.0, 0.0, 1.0], dtype))
    Q = jnp.where(use[:, None], Q.astype(dtype), jnp.array([0.0, 0.0, 1.0], dtype))

    dP, aP, cP = ray_covariances(P, noise)
    dQ, aQ, cQ = ray_covariances(Q, noise)
    eye = jnp.eye(3, dtype=dtype)
    Sigma_P = cP[:, None, None] * eye + (aP - cP)[:, None, None] * dP[:, :, None] * dP[:, None, :]
    Sigma_Q = cQ[:, None, None] * eye + (aQ - cQ)[:, None, None] * dQ[:, :, None] * dQ[:, None, :]
    sqrt_w = jnp.sqrt(w)
    w_sum = jnp.maximum(jnp.sum(w), 1e-12)

    def whitened(R, t):
        """(N, 3) residuals L(R)⁻¹ (q − R p − t), scaled by √w (zero where unused)."""
        e = Q - (_mm(P, R.T) + t)
        Sigma = Sigma_Q + jnp.einsum("ab,nbc,dc->nad", R, Sigma_P, R, precision=_HIGHEST)
        return _chol_solve3(Sigma, e) * sqrt_w[:, None]

    def perturbed(pose, c, delta):
        dR = so3.exp(delta[:3])
        return _mm(dR, pose.R), _mm(dR, pose.t - c) + c + delta[3:]

    def step(_, carry):
        pose, lam, cost = carry
        c = jnp.sum((_mm(P, pose.R.T) + pose.t) * w[:, None], axis=0) / w_sum

        def r_of(delta):
            return whitened(*perturbed(pose, c, delta)).reshape(-1)

        delta = marquardt_step(r_of, lam, dtype)
        R_new, t_new = perturbed(pose, c, delta)
        r_new = whitened(R_new, t_new)
        cost_new = jnp.sum(r_new * r_new)
        # Levenberg–Marquardt: keep a step only if it lowers the cost, else damp harder.
        better = jnp.isfinite(cost_new) & (cost_new < cost)
        pose = Pose(jnp.where(better, R_new, pose.R), jnp.where(better, t_new, pose.t))
        lam = jnp.where(better, lam * 0.3, lam * 10.0)
        return pose, lam, jnp.where(better, cost_new, cost)

    init = Pose(jnp.asarray(init.R, dtype), jnp.asarray(init.t, dtype))
    r0 = whitened(init.R, init.t)
    carry = (init, jnp.asarray(damping, dtype), jnp.sum(r0 * r0))
    pose, _, _ = jax.lax.fori_loop(0, int(iterations), step, carry)
    finite = jnp.all(jnp.isfinite(pose.R)) & jnp.all(jnp.isfinite(pose.t))
    return Pose(jnp.where(finite, pose.R, init.R), jnp.where(finite, pose.t, init.t))
