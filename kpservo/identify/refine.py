"""Refinement of a rigid group's poses under the anisotropic depth-noise model (NumPy float64).

RANSAC-KU (``geometry.ransac_kabsch``) fits each frame with an isotropic least-squares Kabsch
in float32. The keypoints' noise is far from isotropic: depth noise σ z along the ray (1 % at
1.2 m: 12 mm) against a lateral noise of about a millimetre, so an isotropic fit lets the
depth noise of a few keypoints tilt the pose by degrees, and every joint axis found from the
poses inherits it. Here the poses and the group's frame-0 points are refined together by
alternating weighted least squares (a small bundle adjustment, the camera fixed):

* per frame k, Gauss–Newton on Σ_i w_ik r_ikᵀ Λ_ik r_ik with r_ik = p_ik − (R_k x_i + t_k)
  and Λ_ik = Σ_ik⁻¹, Σ = σ² p pᵀ + σ_l² I (depth along the ray; ``segment``'s noise model);
* per keypoint i, the information-weighted mean x_i = (Σ_k R_kᵀ Λ_ik R_k)⁻¹ Σ_k R_kᵀ Λ_ik
  (p_ik − t_k);
* weights w from a Huber rule on the Mahalanobis distance (c = ``huber``), 0 beyond ``gate``
  (gross outliers, a keypoint on the wrong body).

Gauge: frame 0 is the identity at the end (x in frame-0 coordinates), as ``segment`` keeps it.
"""

from __future__ import annotations

import numpy as np


def information(P: np.ndarray, sigma_rel: float, sigma_lat: float) -> np.ndarray:
    """P (..., 3) observed points -> Λ = Σ⁻¹ (..., 3, 3) for Σ = σ² p pᵀ + σ_l² I."""
    pp = np.sum(P * P, axis=-1)
    beta = sigma_rel**2 / (sigma_lat**2 + sigma_rel**2 * pp)
    outer = P[..., :, None] * P[..., None, :]
    return (np.eye(3) - beta[..., None, None] * outer) / sigma_lat**2


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def _exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues, w (..., 3) -> (..., 3, 3)."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _skew(w)
    small = th < 1e-12
    a = np.where(small, 1.0, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5, (1 - np.cos(th)) / np.where(small, 1.0, th) ** 2)
    return np.eye(3) + a * K + b * (K @ K)


def _weights(r, Lam, use, huber, gate):
    m = np.sqrt(np.maximum(np.sum(r * (Lam @ r[..., None])[..., 0], axis=-1), 0.0))
    w = np.where(m <= huber, 1.0, huber / np.maximum(m, 1e-12))
    return np.where(use & (m < gate), w, 0.0)


def refine_group(
    P: np.ndarray,
    use: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    X: np.ndarray,
    sigma_rel: float,
    sigma_lat: float,
    iterations: int = 4,
    huber: float = 2.0,
    gate: float = 5.0,
):
    """P (T, N, 3) observations of the group's members; use (T, N) bool, which observations
    count; R (T, 3, 3), t (T, 3) starting poses (frame-0 points x ↦ R x + t); X (N, 3)
    starting frame-0 points (finite where any ``use``). -> (R, t, X, ok (T,)) refined, gauge
    frame 0 = identity; frames with fewer than 3 weighted observations keep their pose and are
    not ok.
    """
    P = np.where(use[..., None], np.nan_to_num(P), 0.0)
    R, t, X = R.astype(float).copy(), t.astype(float).copy(), np.nan_to_num(X).astype(float)
    Lam = information(P, sigma_rel, sigma_lat)  # (T, N, 3, 3)
    T = P.shape[0]
    ok = use.sum(1) >= 3
    for _ in range(iterations):
        # poses, one Gauss–Newton step per frame (two when far from the optimum)
        for _ in range(2):
            # batched products as matmuls (numpy's three-operand einsum loops in C per entry)
            Y = X[None] @ R.transpose(0, 2, 1)
            r = P - Y - t[:, None]
            w = _weights(r, Lam, use, huber, gate)
            J = np.concatenate([-_skew(Y), np.broadcast_to(np.eye(3), Y.shape + (3,))], -1)
            WL = w[..., None, None] * Lam
            Jr = J.reshape(T, -1, 6)  # (T, 3N, 6)
            H = Jr.transpose(0, 2, 1) @ (WL @ J).reshape(T, -1, 6)
            g = (Jr.transpose(0, 2, 1) @ (WL @ r[..., None]).reshape(T, -1, 1))[..., 0]
            good = ok & (np.sum(w > 0, axis=1) >= 3)
            H = np.where(good[:, None, None], H, np.eye(6))
            d = np.linalg.solve(H + 1e-9 * np.eye(6), np.where(good[:, None], g, 0.0)[..., None])
            d = d[..., 0]
            dR = _exp(d[:, :3])
            R = dR @ R
            t = t + d[:, 3:]
        # points: information-weighted means of the back-mapped observations
        r = P - X[None] @ R.transpose(0, 2, 1) - t[:, None]
        w = _weights(r, Lam, use, huber, gate) * ok[:, None]
        Rt = R.transpose(0, 2, 1)[:, None]  # (T, 1, 3, 3)
        RtWL = Rt @ (w[..., None, None] * Lam)
        A = RtWL @ R[:, None]  # RᵀΛR
        b = (RtWL @ (P - t[:, None])[..., None])[..., 0]
        As, bs = A.sum(0), b.sum(0)
        has = np.sum(w > 0, axis=0) >= 2
        As = np.where(has[:, None, None], As, np.eye(3))
        Xn = np.linalg.solve(As, np.where(has[:, None], bs, X)[..., None])[..., 0]
        X = np.where(has[:, None], Xn, X)
    R, t, X = gauge_frame0(R, t, X, ok)
    return R, t, X, ok


def gauge_frame0(R, t, X, ok):
    """Re-express poses (K, 3, 3), (K, 3) and points X (N, 3) so that frame 0's pose is the
    identity (X in frame-0 coordinates; the observations R X + t unchanged); frames not ok
    get the identity. -> (R, t, X)."""
    R0, t0 = R[0].copy(), t[0].copy()
    X = X @ R0.T + t0
    R = R @ R0.T
    t = t - np.einsum("kab,b->ka", R, t0)
    R = np.where(ok[:, None, None], R, np.eye(3))
    t = np.where(ok[:, None], t, 0.0)
    return R, t, X
