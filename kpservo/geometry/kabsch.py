"""Weighted Kabsch–Umeyama: the rigid (or similarity) transform that best maps P onto Q.

``kabsch_umeyama(P, Q, w)`` minimises ``Σ_i w_i ‖Q_i − (s R P_i + t)‖²`` over R ∈ SO(3), t and
(optionally) s > 0, for ONE problem (vmap at the call site).

Rotation solvers (``method=``), all maximising ``tr(Rᵀ H)`` over SO(3) so all are
reflection-safe (det R = +1 always):

- ``"horn_power"`` (default): Horn's 4×4 quaternion matrix N, shifted to be positive
  semi-definite, raised to the power 2^k by k repeated squarings (normalised each time) in
  plain elementwise jnp arithmetic; the dominant eigenvector is the column of the result with
  the largest diagonal. Branch-free, no solver call, finite gradients (also at the identity),
  fuses into the surrounding kernel on GPU. Accuracy: error ~ r^(2^k) with
  r = (λ₂ + c)/(λ₁ + c); at k = 20 this is below float32 resolution unless the data are so
  close to collinear that eigh is no better (float32 N then limits both).
- ``"horn"``: the same N, largest eigenvector by ``jnp.linalg.eigh`` (NaN gradients when
  the other eigenvalues repeat, e.g. at the identity with isotropic points).
- ``"svd"``: Umeyama's SVD with the det correction (``jnp.linalg.svd``; slow, launch-bound
  cuSOLVER call on GPU; NaN gradients at repeated singular values).

Measured choice: see scripts/bench_geometry.py (section "solvers") and docs/architecture.md.

References: B. K. P. Horn, "Closed-form solution of absolute orientation using unit
quaternions", JOSA A 4(4), 1987 (the matrix N, Sec. 4); S. Umeyama, IEEE TPAMI 13(4), 1991
(scale and the det correction).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass
from kpservo.geometry.se3 import Pose

METHODS = ("horn_power", "horn", "svd")
_HIGHEST = jax.lax.Precision.HIGHEST  # GPU float32 matmuls default to TF32 (~1e-3)


def _mm(a, b):
    return jnp.matmul(a, b, precision=_HIGHEST)


# Repeated squarings for "horn_power": exponent 2^20. Each squaring is one 4×4 product (64
# multiply-adds), far cheaper than one eigh call. The error shrinks like r^(2^k): k = 10 broke
# down (tens of degrees) on thin 3-point triangles (r ≈ 0.999); from k = 18 on the error
# matched eigh's on every test case (float32 then limits both), so 20 leaves a margin.
_POWER_SQUARINGS = 20
# |λ_min| of a traceless symmetric 4×4 matrix is at most sqrt(3/4)·‖N‖_F, so this shift makes
# N + c I positive semi-definite without computing any eigenvalue.
_SHIFT_FACTOR = 0.8660254037844386 * 1.0001


@pytree_dataclass
class KabschResult:
    """Result of one weighted Kabsch–Umeyama fit.

    Attributes:
        pose: ``Pose(R (3, 3), t (3,) metres)``; the fit maps P to Q as ``s R p + t``.
        scale: () float, s (1.0 unless ``with_scale``).
        ok: () bool, False for degenerate input (< 3 points of positive weight, collinear P or
            Q, zero scale); the pose is then still finite but meaningless.
        rms: () float, metres: sqrt(Σ w ‖q − (s R p + t)‖² / Σ w), 0 when no weight.
    """

    pose: Pose
    scale: jnp.ndarray
    ok: jnp.ndarray
    rms: jnp.ndarray

    @property
    def R(self) -> jnp.ndarray:
        return self.pose.R

    @property
    def t(self) -> jnp.ndarray:
        return self.pose.t


def horn_matrix(S: jnp.ndarray) -> jnp.ndarray:
    """Horn's symmetric 4×4 matrix N: for a unit quaternion q, qᵀ N q = Σ_i w_i q̃_iᵀ R(q) p̃_i.

    S: (3, 3) with S[a, b] = Σ_i w_i p̃_ia q̃_ib -> (4, 4). (Horn 1987, Sec. 4, eq. for N.)
    Quaternion order (w, x, y, z).
    """
    assert S.shape == (3, 3), S.shape
    xx, xy, xz = S[0, 0], S[0, 1], S[0, 2]
    yx, yy, yz = S[1, 0], S[1, 1], S[1, 2]
    zx, zy, zz = S[2, 0], S[2, 1], S[2, 2]
    return jnp.stack(
        [
            jnp.stack([xx + yy + zz, yz - zy, zx - xz, xy - yx]),
            jnp.stack([yz - zy, xx - yy - zz, xy + yx, zx + xz]),
            jnp.stack([zx - xz, xy + yx, -xx + yy - zz, yz + zy]),
            jnp.stack([xy - yx, zx + xz, yz + zy, -xx - yy + zz]),
        ]
    )


def quaternion_to_matrix(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix of a (not necessarily unit, nonzero) quaternion (w, x, y, z).

    q: (4,) -> (3, 3). Homogeneous form divided by ‖q‖², so no separate normalisation.
    """
    assert q.shape == (4,), q.shape
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = w * w + x * x + y * y + z * z
    n = jnp.where(n > 0, n, jnp.ones_like(n))
    R = jnp.stack(
        [
            jnp.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]),
        ]
    )
    return R / n


def _sym4_square(m: dict) -> dict:
    # M·M of a symmetric 4×4 held as its 10 upper entries {(i, j): array}, i ≤ j, written out
    # as scalar multiply-adds: no dot_general (no TF32 on GPU) and no reduction over a size-4
    # axis, so under vmap the whole solve is one elementwise fusion.
    g = lambda i, j: m[(i, j) if i <= j else (j, i)]
    return {
        (i, j): g(i, 0) * g(0, j) + g(i, 1) * g(1, j) + g(i, 2) * g(2, j) + g(i, 3) * g(3, j)
        for i in range(4)
        for j in range(i, 4)
    }


def _rotation_horn_power(S: jnp.ndarray) -> jnp.ndarray:
    # Horn's N (horn_matrix) entry by entry; the same shifted power iteration as before.
    xx, xy, xz = S[0, 0], S[0, 1], S[0, 2]
    yx, yy, yz = S[1, 0], S[1, 1], S[1, 2]
    zx, zy, zz = S[2, 0], S[2, 1], S[2, 2]
    N = {
        (0, 0): xx + yy + zz, (0, 1): yz - zy, (0, 2): zx - xz, (0, 3): xy - yx,
        (1, 1): xx - yy - zz, (1, 2): xy + yx, (1, 3): zx + xz,
        (2, 2): -xx + yy - zz, (2, 3): yz + zy,
        (3, 3): -xx - yy + zz,
    }  # fmt: skip
    diag = [(i, i) for i in range(4)]
    off = [k for k in N if k[0] != k[1]]
    fro_sq = sum(N[k] * N[k] for k in diag) + 2.0 * sum(N[k] * N[k] for k in off)
    c = _SHIFT_FACTOR * jnp.sqrt(fro_sq)
    # The tiny extra shift keeps an all-zero S (no weight) finite: M = εI → identity rotation.
    tiny = jnp.asarray(jnp.finfo(xx.dtype).tiny, xx.dtype) * 1e6
    M = {k: (v + c + tiny if k[0] == k[1] else v) for k, v in N.items()}
    tr = sum(M[k] for k in diag)
    M = {k: v / tr for k, v in M.items()}
    for _ in range(_POWER_SQUARINGS):
        M2 = _sym4_square(M)
        tr = jnp.maximum(sum(M2[k] for k in diag), tiny)
        M = {k: v / tr for k, v in M2.items()}
    # M ≈ v vᵀ: its largest-diagonal column is ∝ v and has the best relative accuracy
    # (first maximum on ties, as argmax).
    g = lambda i, j: M[(i, j) if i <= j else (j, i)]
    d = [M[k] for k in diag]
    j1 = d[1] > d[0]
    m01 = jnp.maximum(d[0], d[1])
    j2 = d[2] > m01
    m012 = jnp.maximum(m01, d[2])
    j3 = d[3] > m012
    v = []
    for i in range(4):
        col = jnp.where(j1, g(i, 1), g(i, 0))
        col = jnp.where(j2, g(i, 2), col)
        v.append(jnp.where(j3, g(i, 3), col))
    # One plain power step with the unnormalised shifted N polishes the rounding of the squares.
    Nc = lambda i, j: N[(i, j) if i <= j else (j, i)] + (c if i == j else 0.0)
    v = [Nc(i, 0) * v[0] + Nc(i, 1) * v[1] + Nc(i, 2) * v[2] + Nc(i, 3) * v[3] for i in range(4)]
    good = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]) > 0
    one, zero = jnp.ones_like(v[0]), jnp.zeros_like(v[0])
    v = [jnp.where(good, vi, e) for vi, e in zip(v, (one, zero, zero, zero), strict=True)]
    return quaternion_to_matrix(jnp.stack(v))


def _rotation_horn_eigh(S: jnp.ndarray) -> jnp.ndarray:
    _, vecs = jnp.linalg.eigh(horn_matrix(S))
    return quaternion_to_matrix(vecs[:, -1])


def _rotation_svd(S: jnp.ndarray) -> jnp.ndarray:
    # Maximise tr(R Sᵀ... ) : with H = Sᵀ = Σ q̃ p̃ᵀ = U Σ Vᵀ, R = U diag(1, 1, det(U Vᵀ)) Vᵀ.
    H = S.T
    U, _, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(_mm(U, Vt)))
    d = jnp.where(d == 0, 1.0, d)
    D = jnp.diag(jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d]))
    return _mm(_mm(U, D), Vt)


def rotation_from_covariance(S: jnp.ndarray, method: str = "horn_power") -> jnp.ndarray:
    """argmax_{R ∈ SO(3)} Σ q̃ᵀ R p̃ given S = Σ w p̃ q̃ᵀ (S[a, b] = Σ w p̃_a q̃_b).

    S: (3, 3) -> R: (3, 3), det R = +1.
    """
    assert S.shape == (3, 3), S.shape
    if method == "horn_power":
        return _rotation_horn_power(S)
    if method == "horn":
        return _rotation_horn_eigh(S)
    if method == "svd":
        return _rotation_svd(S)
    raise ValueError(f"unknown Kabsch method {method!r}; choose one of {METHODS}")


def _second_invariant(C: jnp.ndarray) -> jnp.ndarray:
    # Sum of principal 2×2 minors = λ1λ2 + λ1λ3 + λ2λ3; ≈ λ1λ2 for a thin cloud, 0 if collinear.
    return (
        C[0, 0] * C[1, 1]
        - C[0, 1] * C[1, 0]
        + C[0, 0] * C[2, 2]
        - C[0, 2] * C[2, 0]
        + C[1, 1] * C[2, 2]
        - C[1, 2] * C[2, 1]
    )


def _not_collinear(X: jnp.ndarray, w: jnp.ndarray, tol: float) -> jnp.ndarray:
    """X: (N, 3) centred, w: (N,) -> () bool: λ₂/λ₁ of the scatter above tol² (std ratio tol)."""
    C = jnp.einsum("n,na,nb->ab", w, X, X, precision=_HIGHEST)
    tr = jnp.trace(C)
    return (tr > 0) & (_second_invariant(C) > (tol * tol) * tr * tr)


def usable(w: jnp.ndarray, P: jnp.ndarray, Q: jnp.ndarray) -> jnp.ndarray:
    """(N,) bool: correspondences a fit may use: positive, finite weight and finite points.

    A non-finite weight counts as unused: √inf or inf·0 would poison the fit.
    """
    return (
        (w > 0)
        & jnp.isfinite(w)
        & jnp.all(jnp.isfinite(P), axis=1)
        & jnp.all(jnp.isfinite(Q), axis=1)
    )


def kabsch_umeyama(
    P: jnp.ndarray,
    Q: jnp.ndarray,
    weights: jnp.ndarray | None = None,
    with_scale: bool = False,
    *,
    method: str = "horn_power",
    collinear_tol: float = 1e-3,
) -> KabschResult:
    """Weighted least-squares rigid (or similarity) fit: argmin Σ w ‖Q − (s R P + t)‖².

    Args:
        P: (N, 3) float, metres: points in the reference frame.
        Q: (N, 3) float, metres: corresponding points in the current frame.
        weights: (N,) float ≥ 0, or None for all ones. Rows whose weight is 0 (or negative, or
            not finite), or whose P or Q has a non-finite entry, take no part, so they may hold
            NaN/inf.
        with_scale: also fit s > 0 (Umeyama); otherwise s = 1.
        method: rotation solver, one of ``"horn_power"`` (default, branch-free), ``"horn"``
            (eigh), ``"svd"``; see the module docstring.
        collinear_tol: P or Q whose weighted scatter has std ratio σ₂/σ₁ below this counts
            as collinear (ok=False).

    Returns:
        KabschResult(pose, scale, ok, rms); always finite.
    """
    P = jnp.asarray(P)
    Q = jnp.asarray(Q)
    if P.ndim != 2 or P.shape[-1] != 3 or Q.shape != P.shape:
        raise ValueError(f"P and Q must both be (N, 3), got {P.shape} and {Q.shape}")
    if method not in METHODS:
        raise ValueError(f"unknown Kabsch method {method!r}; choose one of {METHODS}")
    dtype = jnp.result_type(P.dtype, Q.dtype, jnp.float32)
    P = P.astype(dtype)
    Q = Q.astype(dtype)
    n = P.shape[0]
    if weights is None:
        w = jnp.ones((n,), dtype)
    else:
        w = jnp.asarray(weights, dtype)
        if w.shape != (n,):
            raise ValueError(f"weights must be ({n},), got {w.shape}")

    use = usable(w, P, Q)
    # Mask before multiplying: 0 * NaN is NaN.
    w = jnp.where(use, w, 0.0)
    P = jnp.where(use[:, None], P, 0.0)
    Q = jnp.where(use[:, None], Q, 0.0)
    w_sum = jnp.sum(w)
    has_weight = w_sum > 0
    w_n = w / jnp.where(has_weight, w_sum, 1.0)

    p_bar = jnp.einsum("n,na->a", w_n, P, precision=_HIGHEST)
    q_bar = jnp.einsum("n,na->a", w_n, Q, precision=_HIGHEST)
    Pc = jnp.where(use[:, None], P - p_bar, 0.0)
    Qc = jnp.where(use[:, None], Q - q_bar, 0.0)
    # S[a, b] = Σ w p̃_a q̃_b, full float32 (GPU matmuls default to TF32).
    S = jnp.einsum("n,na,nb->ab", w_n, Pc, Qc, precision=_HIGHEST)
    R = rotation_from_covariance(S, method)

    if with_scale:
        var_p = jnp.einsum("n,na,na->", w_n, Pc, Pc, precision=_HIGHEST)
        # Σ w q̃ᵀ R p̃ = Σ_ab R_ab Σ w q̃_a p̃_b = Σ_ab R_ab S_ba.
        num = jnp.sum(R * S.T)
        scale_ok = (var_p > 0) & (num > 0)
        s = jnp.where(scale_ok, num / jnp.where(var_p > 0, var_p, 1.0), 1.0)
    else:
        scale_ok = jnp.asarray(True)
        s = jnp.ones((), dtype)

    t = q_bar - s * _mm(R, p_bar)
    resid = Qc - s * _mm(Pc, R.T)
    ms = jnp.einsum("n,na,na->", w_n, resid, resid, precision=_HIGHEST)
    rms = jnp.sqrt(jnp.maximum(ms, 0.0))

    n_used = jnp.sum(use)
    ok = (
        (n_used >= 3)
        & has_weight
        & _not_collinear(Pc, w_n, collinear_tol)
        & _not_collinear(Qc, w_n, collinear_tol)
        & scale_ok
    )
    return KabschResult(pose=Pose(R, t), scale=s, ok=ok, rms=rms)


# ---------------------------------------------------------------------------------------------
# Fits from weighted moments (the RANSAC refits: one reduction over the points, no gather)
# ---------------------------------------------------------------------------------------------

# Per-point moment layout of ``point_moments``: [1, p (3), q (3), p_a q_b (9, at 3a + b),
# p_a p_b (6: xx xy xz yy yz zz), q_a q_b (6)].
MOMENT_SIZE = 28
_SYM = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def point_moments(P: jnp.ndarray, Q: jnp.ndarray) -> jnp.ndarray:
    """Per-point moments whose weighted sum ``kabsch_from_moments`` fits from.

    P, Q: (N, 3) metres (centre them first, e.g. on the centroid of the valid points, so the
    moments lose little to float32 cancellation) -> (N, MOMENT_SIZE). A weighted fit is then
    ``kabsch_from_moments(jnp.sum(w[:, None] * point_moments(P, Q), axis=0))``: one pass over
    the points (one reduction fusion under vmap), whatever subset ``w`` selects.
    """
    assert P.ndim == 2 and P.shape[1] == 3 and Q.shape == P.shape, (P.shape, Q.shape)
    p = [P[:, a] for a in range(3)]
    q = [Q[:, a] for a in range(3)]
    cols = [jnp.ones_like(p[0]), *p, *q]
    cols += [p[a] * q[b] for a in range(3) for b in range(3)]
    cols += [p[a] * p[b] for a, b in _SYM]
    cols += [q[a] * q[b] for a, b in _SYM]
    return jnp.stack(cols, axis=1)


def _scatter_not_collinear(C: dict, tol: float) -> jnp.ndarray:
    # _not_collinear on a symmetric 3×3 held as {(a, b): value}, a ≤ b.
    tr = C[(0, 0)] + C[(1, 1)] + C[(2, 2)]
    inv2 = (
        C[(0, 0)] * C[(1, 1)]
        - C[(0, 1)] * C[(0, 1)]
        + C[(0, 0)] * C[(2, 2)]
        - C[(0, 2)] * C[(0, 2)]
        + C[(1, 1)] * C[(2, 2)]
        - C[(1, 2)] * C[(1, 2)]
    )
    return (tr > 0) & (inv2 > (tol * tol) * tr * tr)


def kabsch_from_moments(
    moments: jnp.ndarray, *, method: str = "horn_power", collinear_tol: float = 1e-3
) -> KabschResult:
    """``kabsch_umeyama`` (rigid, s = 1) from summed moments, for 0/1 weights (masks).

    moments: (MOMENT_SIZE,) = Σ_i w_i point_moments(P, Q)_i with w_i ∈ {0, 1}, so that its
    first entry Σ w is the number of points used. Returns the same KabschResult as
    ``kabsch_umeyama(P, Q, w)`` up to float32 rounding: the covariances are taken about the
    weighted centroids (S = Σ w p qᵀ / Σ w − p̄ q̄ᵀ); ok needs ≥ 3 points and neither P nor Q
    collinear (the same test).
    """
    assert moments.shape == (MOMENT_SIZE,), moments.shape
    if method not in METHODS:
        raise ValueError(f"unknown Kabsch method {method!r}; choose one of {METHODS}")
    m = moments
    w_sum = m[0]
    has_weight = w_sum > 0
    inv = 1.0 / jnp.where(has_weight, w_sum, 1.0)
    p_bar = [m[1 + a] * inv for a in range(3)]
    q_bar = [m[4 + a] * inv for a in range(3)]
    S = jnp.stack(
        [
            jnp.stack([m[7 + 3 * a + b] * inv - p_bar[a] * q_bar[b] for b in range(3)])
            for a in range(3)
        ]
    )
    C_p = {ab: m[16 + i] * inv - p_bar[ab[0]] * p_bar[ab[1]] for i, ab in enumerate(_SYM)}
    C_q = {ab: m[22 + i] * inv - q_bar[ab[0]] * q_bar[ab[1]] for i, ab in enumerate(_SYM)}
    R = rotation_from_covariance(S, method)
    # t = q̄ − R p̄; residual: tr C_q + tr C_p − 2 Σ_ab R_ab S_ba (Σ w q̃ᵀ R p̃ / Σ w).
    t = jnp.stack([q_bar[a] - (R[a, 0] * p_bar[0] + R[a, 1] * p_bar[1] + R[a, 2] * p_bar[2])
                   for a in range(3)])  # fmt: skip
    cross = sum(R[a, b] * S[b, a] for a in range(3) for b in range(3))
    ms = (C_q[(0, 0)] + C_q[(1, 1)] + C_q[(2, 2)]) + (C_p[(0, 0)] + C_p[(1, 1)] + C_p[(2, 2)])
    rms = jnp.sqrt(jnp.maximum(ms - 2.0 * cross, 0.0))
    ok = (
        (w_sum >= 2.5)  # ≥ 3 points: Σ w is an integer count here
        & _scatter_not_collinear(C_p, collinear_tol)
        & _scatter_not_collinear(C_q, collinear_tol)
    )
    return KabschResult(pose=Pose(R, t), scale=jnp.ones((), m.dtype), ok=ok, rms=rms)
