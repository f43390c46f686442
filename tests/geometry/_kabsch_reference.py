"""TODAY'S (pre-speed-issue) kabsch.py, verbatim: the reference of _ransac_reference.py.

Original docstring: Weighted Kabsch–Umeyama: the rigid (or similarity) transform that best
maps P onto Q.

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


def _matmul4(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    # Elementwise products and a sum, not dot_general: no TF32 on GPU, and XLA fuses it.
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def _rotation_horn_power(S: jnp.ndarray) -> jnp.ndarray:
    N = horn_matrix(S)
    c = _SHIFT_FACTOR * jnp.sqrt(jnp.sum(N * N))
    # The tiny extra shift keeps an all-zero S (no weight) finite: M = εI → identity rotation.
    tiny = jnp.asarray(jnp.finfo(N.dtype).tiny, N.dtype) * 1e6
    M = N + (c + tiny) * jnp.eye(4, dtype=N.dtype)
    M = M / jnp.trace(M)

    def square(_, M):
        M2 = _matmul4(M, M)
        return M2 / jnp.maximum(jnp.trace(M2), tiny)

    M = jax.lax.fori_loop(0, _POWER_SQUARINGS, square, M, unroll=True)
    # M ≈ v vᵀ: its largest-diagonal column is ∝ v and has the best relative accuracy.
    j = jnp.argmax(jnp.diagonal(M))
    v = M[:, j]
    # One plain power step with the unnormalised shifted N polishes the rounding of the squares.
    v = jnp.sum((N + c * jnp.eye(4, dtype=N.dtype)) * v[None, :], axis=1)
    v = jnp.where(jnp.sum(v * v) > 0, v, jnp.array([1.0, 0.0, 0.0, 0.0], dtype=N.dtype))
    return quaternion_to_matrix(v)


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
