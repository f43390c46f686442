"""RANSAC around Kabsch–Umeyama (MSAC scoring, local optimisation), one problem per call.

Pipeline for one problem (vmap at the call site for batches):

1. Mask invalid rows (they may hold NaN) and centre P and Q on their valid centroids, so the
   expanded residual below loses little to float32 cancellation.
2. Draw ``num_hypotheses`` 3-point samples uniformly among the valid points, without repeats
   inside a sample (sequential draw from shrinking ranges; O(H) random numbers, no sort of
   H × N keys).
3. Fit each sample in closed form, no eigensolver: for 3 points the least-squares rotation maps
   the triangle normal of P onto that of Q (both are null vectors of the rank-2 covariance)
   and is then a 2-D Procrustes rotation in the plane, cos/sin from two sums. Samples whose
   triangle is nearly degenerate (2·area / longest edge² below ``min_sample_sine``, in P or Q)
   are rejected. Written as scalar arithmetic on components (no dot_general, no reduction
   over a size-3 axis), so under vmap all H fits are one elementwise fusion.
4. Score all hypotheses: MSAC cost Σ_n min(‖R_h p_n + t_h − q_n‖², τ²). On GPU the residual
   is written out per (h, n) from the 12 numbers of (R_h, t_h) and the 6 of (p_n, q_n) and
   summed over n in the same expression: under vmap XLA emits one reduction fusion that reads
   (B, H, 12) and (B, N, 6) and never writes (B, H, N) (nor (H, N, 3)); the direct form also
   has no cancellation. On CPU, where XLA runs such a fusion as scalar loops, it is the
   expanded form ‖p‖² + ‖q‖² + ‖t‖² − 2 qᵀR p + 2 (Rᵀt)ᵀp − 2 tᵀq as ONE (H, 16) × (16, N)
   GEMM (16 per-point features q ⊗ p, p, q, 1; (H, N, 3) is never formed).
   (P. H. S. Torr and A. Zisserman, "MLESAC", CVIU 78, 2000, for the truncated cost.)
5. Local optimisation (O. Chum, J. Matas, J. Kittler, "Locally optimized RANSAC", DAGM 2003):
   refit the best hypothesis by weighted Kabsch on its inliers, keep it if the MSAC cost does
   not rise, ``lo_iterations`` rounds, then a final refit on all inliers. Each refit is
   ``kabsch_from_moments`` of the inliers' summed moments: one pass over the points computes
   a candidate's residuals, its MSAC cost and the moments of its inlier set together (no
   gather of inliers, no second pass); a rejected refit leaves the moments, so the next
   round repeats it exactly as re-evaluating the unchanged pose would.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass
from kpservo.geometry.kabsch import METHODS, kabsch_from_moments, point_moments
from kpservo.geometry.se3 import Pose

# Inlier distance on the 3-D residual ‖Q − (R P + t)‖, metres, for every caller (pixel level,
# batch engine, apps): 2 % depth noise at 1 m, sampled with a 5×5 median, leaves ~4 mm per
# point; 2 cm keeps those and still rejects gross outliers (a keypoint on the wrong surface).
DEFAULT_THRESHOLD_M = 0.02

_HIGHEST = jax.lax.Precision.HIGHEST  # GPU float32 matmuls default to TF32 (~1e-3)


def _mm(a, b):
    return jnp.matmul(a, b, precision=_HIGHEST)


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


@pytree_dataclass
class RansacResult:
    """Result of ``ransac_kabsch`` for one problem.

    Attributes:
        pose: ``Pose(R (3, 3), t (3,) metres)`` mapping P to Q (``q ≈ R p + t``); the identity
            when ``ok`` is False.
        inliers: (N,) bool, valid points with residual ‖R p + t − q‖ < threshold under the
            final pose; all False when ``ok`` is False.
        num_inliers: () int32, ``inliers.sum()``.
        rms: () float, metres: RMS residual over the inliers (0 when there are none).
        ok: () bool: ≥ 3 valid points, a non-degenerate sample, at least ``min_inliers``
            inliers and a non-collinear inlier set.
    """

    pose: Pose
    inliers: jnp.ndarray
    num_inliers: jnp.ndarray
    rms: jnp.ndarray
    ok: jnp.ndarray


def sample_triples(key: jax.Array, valid: jnp.ndarray, num_samples: int) -> jnp.ndarray:
    """Uniform 3-subsets of the valid indices, three distinct indices per sample.

    key: PRNG key; valid: (N,) bool -> (num_samples, 3) int32 indices into N. With fewer than
    3 valid points the indices are still in range (but may repeat or be invalid).
    """
    (n_total,) = valid.shape
    n = jnp.sum(valid).astype(jnp.int32)
    # Valid indices first, in index order (stable), so rank k -> order[k].
    order = jnp.argsort(~valid, stable=True).astype(jnp.int32)
    u = jax.random.uniform(key, (num_samples, 3), dtype=jnp.float32)

    def draw(ui, size):
        k = jnp.floor(ui * size.astype(jnp.float32)).astype(jnp.int32)
        return jnp.clip(k, 0, jnp.maximum(size - 1, 0))

    a = draw(u[:, 0], n)
    b = draw(u[:, 1], n - 1)
    b = b + (b >= a)
    c = draw(u[:, 2], n - 2)
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    c = c + (c >= lo)
    c = c + (c >= hi)
    ranks = jnp.clip(jnp.stack([a, b, c], axis=1), 0, n_total - 1)
    return order[ranks]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _sub3(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _safe_normalize(v, fallback):
    # v, fallback: 3-tuples of arrays -> (unit 3-tuple, |v|²)
    n2 = _dot3(v, v)
    good = n2 > 0
    inv = jax.lax.rsqrt(jnp.where(good, n2, 1.0))
    return tuple(jnp.where(good, vi * inv, fi) for vi, fi in zip(v, fallback, strict=True)), n2


def triangle_fit(
    p: jnp.ndarray, q: jnp.ndarray, min_sine: float
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Closed-form least-squares rigid fit of 3 point pairs, no eigensolver.

    p, q: (3, 3) rows are points (metres) -> (R (3, 3), t (3,), good () bool). ``good`` is
    False when either triangle has 2·area / longest edge² < min_sine (near-collinear).
    For planar sets the LS rotation sends the normal of P to the normal of Q (both span the
    null spaces of the covariance), then is a 2-D Procrustes rotation in the plane.
    Scalar arithmetic on components throughout (see the module docstring, step 3).
    """
    assert p.shape == (3, 3) and q.shape == (3, 3), (p.shape, q.shape)
    zero = jnp.zeros_like(p[0, 0])
    one = jnp.ones_like(zero)
    ex = (one, zero, zero)
    ez = (zero, zero, one)

    def frame(x):
        x0, x1, x2 = (tuple(x[i, a] for a in range(3)) for i in range(3))
        e01 = _sub3(x1, x0)
        e02 = _sub3(x2, x0)
        e12 = _sub3(x2, x1)
        e3, area2_sq = _safe_normalize(_cross(e01, e02), ez)  # area2_sq = (2·area)²
        e1, _ = _safe_normalize(e01, ex)
        d13 = _dot3(e1, e3)
        e1 = tuple(e1[a] - d13 * e3[a] for a in range(3))  # exact orthogonality after fallbacks
        e1, _ = _safe_normalize(e1, _cross(e3, (ex[0] + ez[0], ex[1] + ez[1], ex[2] + ez[2])))
        e2 = _cross(e3, e1)
        longest_sq = jnp.maximum(jnp.maximum(_dot3(e01, e01), _dot3(e02, e02)), _dot3(e12, e12))
        # sqrt(area2_sq) / longest_sq ≥ min_sine, squared to avoid the root.
        good = (longest_sq > 0) & (area2_sq >= (min_sine * min_sine) * longest_sq * longest_sq)
        mean = tuple((x0[a] + x1[a] + x2[a]) / 3.0 for a in range(3))
        return (x0, x1, x2), mean, (e1, e2, e3), good

    xp, p_bar, F_p, good_p = frame(p)
    xq, q_bar, F_q, good_q = frame(q)
    # In-plane coordinates a_i = ((p_i − p̄)·e1, (p_i − p̄)·e2), likewise b_i; then
    # c = Σ a_i·b_i, s = Σ a_i × b_i (the 2-D Procrustes cos/sin).
    c = zero
    s = zero
    for i in range(3):
        dp = _sub3(xp[i], p_bar)
        dq = _sub3(xq[i], q_bar)
        a0, a1 = _dot3(dp, F_p[0]), _dot3(dp, F_p[1])
        b0, b1 = _dot3(dq, F_q[0]), _dot3(dq, F_q[1])
        c = c + (a0 * b0 + a1 * b1)
        s = s + (a0 * b1 - a1 * b0)
    norm_sq = c * c + s * s
    has = norm_sq > 0
    inv = jnp.where(has, jax.lax.rsqrt(jnp.where(has, norm_sq, 1.0)), 1.0)
    c = jnp.where(has, c * inv, 1.0)
    s = jnp.where(has, s * inv, 0.0)
    # R = F_q R2 F_pᵀ with R2 = [[c, −s, 0], [s, c, 0], [0, 0, 1]]; columns of F are e1, e2, e3.
    g1 = tuple(c * F_q[0][a] + s * F_q[1][a] for a in range(3))  # F_q R2 column 0
    g2 = tuple(-s * F_q[0][a] + c * F_q[1][a] for a in range(3))  # column 1
    g3 = F_q[2]
    R = [[g1[a] * F_p[0][b] + g2[a] * F_p[1][b] + g3[a] * F_p[2][b] for b in range(3)]
         for a in range(3)]  # fmt: skip
    t = [q_bar[a] - (R[a][0] * p_bar[0] + R[a][1] * p_bar[1] + R[a][2] * p_bar[2])
         for a in range(3)]  # fmt: skip
    return jnp.stack([jnp.stack(r) for r in R]), jnp.stack(t), good_p & good_q


def residual_features(Pc: jnp.ndarray, Qc: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Per-point features for the expanded squared residual.

    Pc, Qc: (N, 3) centred points -> (features (N, 16): [q ⊗ p (9, q_a p_b at 3a + b), p, q, 1],
    base (N,) = ‖p‖² + ‖q‖²).
    """
    n = Pc.shape[0]
    qp = (Qc[:, :, None] * Pc[:, None, :]).reshape(n, 9)
    feats = jnp.concatenate([qp, Pc, Qc, jnp.ones((n, 1), Pc.dtype)], axis=1)
    base = jnp.sum(Pc * Pc, axis=1) + jnp.sum(Qc * Qc, axis=1)
    return feats, base


def residual_coefficients(R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
    """Coefficients matching ``residual_features``: R (3, 3), t (3,) -> (16,), so that
    ‖R p + t − q‖² = base + features · coefficients."""
    return jnp.concatenate([-2.0 * R.reshape(9), 2.0 * _mm(R.T, t), -2.0 * t, _dot(t, t)[None]])


def _residuals_sq(R, t, Pc, Qc):
    """‖R p + t − q‖² written out per component. R (..., 3, 3) and t (..., 3) broadcast against
    the points Pc, Qc (N, 3): a (3, 3) pose gives (N,), an (H, 3, 3) stack (H, N). Elementwise
    only, so XLA fuses it into whatever reduces it."""
    lead = R.shape[:-2]
    ex = (slice(None),) * len(lead) + (None,)  # append a point axis to per-pose numbers
    r2 = 0.0
    for a in range(3):
        d = (
            R[..., a, 0][ex] * Pc[:, 0]
            + R[..., a, 1][ex] * Pc[:, 1]
            + R[..., a, 2][ex] * Pc[:, 2]
            + (t[..., a][ex] - Qc[:, a])
        )
        r2 = r2 + d * d
    return r2


def score_fused(Rh, th, Pc, Qc, vf, tau_sq):
    """MSAC costs (H,) of poses Rh (H, 3, 3), th (H, 3) on centred points Pc, Qc (N, 3)
    (weights vf (N,)): the direct residual and the truncated sum in one expression, so XLA
    emits one reduction fusion and never stores (H, N).

    Not the default anywhere: on an H100 (XLA of JAX 0.11.2), with the threshold a traced
    value as the engine passes it, this reduction fusion takes minutes to compile at B ≥ 4096
    worlds (XLA's slow-compile alarm; not done in 150 s, ``scripts/gpu_probe.py
    ransac:fused:16384:traced``), while the expanded form compiles in seconds."""
    return jnp.sum(jnp.minimum(_residuals_sq(Rh, th, Pc, Qc), tau_sq) * vf[None, :], axis=1)


def score_expanded(Rh, th, Pc, Qc, vf, tau_sq):
    """The same costs through the expanded residual as one (H, 16) × (16, N) product
    (``residual_features``): a GEMM, then a reduction over (H, N). The default on every
    platform: XLA:CPU runs the fused reduction of ``score_fused`` as scalar loops, several
    times slower than Eigen's GEMM, and XLA:GPU compiles the fused form for minutes at large
    batch (see ``score_fused``)."""
    feats, base = residual_features(Pc, Qc)
    coefs = jax.vmap(residual_coefficients)(Rh, th)  # (H, 16)
    r2 = base[None, :] + jnp.einsum("hf,nf->hn", coefs, feats, precision=_HIGHEST)
    return jnp.sum(jnp.minimum(jnp.maximum(r2, 0.0), tau_sq) * vf[None, :], axis=1)


SCORINGS = ("auto", "fused", "expanded")


def score_hypotheses(Rh, th, Pc, Qc, vf, tau_sq, scoring: str = "auto"):
    """MSAC costs (H,). ``scoring`` (static): "fused", "expanded", or "auto" (=
    ``score_expanded``, measured the better one on CPU and GPU; the two are equal up to
    float32 rounding, tests/geometry/test_ransac.py)."""
    if scoring == "fused":
        return score_fused(Rh, th, Pc, Qc, vf, tau_sq)
    return score_expanded(Rh, th, Pc, Qc, vf, tau_sq)


def _evaluate(R, t, Pc, Qc, valid, vf, tau_sq):
    """One pass over the points for pose (R, t): (MSAC cost (), inlier moments (28,))."""
    R, t = jax.lax.optimization_barrier((R, t))  # solved once, not once per point
    r2 = _residuals_sq(R, t, Pc, Qc)
    cost = jnp.sum(jnp.minimum(r2, tau_sq) * vf)
    w = (valid & (r2 < tau_sq)).astype(Pc.dtype)
    return cost, jnp.sum(w[:, None] * point_moments(Pc, Qc), axis=0)


def ransac_kabsch(
    key: jax.Array,
    P: jnp.ndarray,
    Q: jnp.ndarray,
    valid: jnp.ndarray,
    *,
    num_hypotheses: int,
    threshold: float | jnp.ndarray,
    lo_iterations: int = 2,
    min_inliers: int | jnp.ndarray = 6,
    min_sample_sine: float = 0.1,
    method: str = "horn_power",
    scoring: str = "auto",
    unroll: bool = False,
) -> RansacResult:
    """Robust rigid fit q ≈ R p + t: RANSAC over 3-point samples, MSAC score, LO refits.

    Args:
        key: JAX PRNG key; the same key gives the same answer.
        P: (N, 3) float, metres, reference-frame points.
        Q: (N, 3) float, metres, current-frame points (row i corresponds to P row i).
        valid: (N,) bool; rows with False (or non-finite P/Q) are ignored and may hold NaN.
        num_hypotheses: static; number of minimal samples H.
        threshold: inlier distance τ, metres (‖R p + t − q‖ < τ); may be traced.
        lo_iterations: static; local-optimisation refits before the final refit.
        min_inliers: fewer final inliers than max(min_inliers, 3) gives ok=False (may be
            traced).
            The default 6 follows the paper (the fewest it trusts for an RBT under RANSAC).
        min_sample_sine: static; minimal samples with 2·area / longest edge² below this (in
            P or Q) are rejected as near-collinear (equilateral: 0.87).
        method: Kabsch rotation solver for the refits (see ``kabsch_umeyama``).
        scoring: static; how the hypotheses are scored (``score_hypotheses``).
        unroll: static; the refits written out one after another (no loop in the program).

    Returns:
        RansacResult(pose, inliers (N,), num_inliers, rms, ok); finite in all cases.
    """
    P = jnp.asarray(P)
    Q = jnp.asarray(Q)
    valid = jnp.asarray(valid)
    if P.ndim != 2 or P.shape[1] != 3 or Q.shape != P.shape:
        raise ValueError(f"P and Q must both be (N, 3), got {P.shape} and {Q.shape}")
    if valid.shape != (P.shape[0],) or valid.dtype != jnp.bool_:
        raise ValueError(f"valid must be ({P.shape[0]},) bool, got {valid.shape} {valid.dtype}")
    if int(num_hypotheses) < 1:
        raise ValueError(f"num_hypotheses must be ≥ 1, got {num_hypotheses}")
    if method not in METHODS:
        raise ValueError(f"unknown Kabsch method {method!r}; choose one of {METHODS}")
    if scoring not in SCORINGS:
        raise ValueError(f"unknown scoring {scoring!r}; choose one of {SCORINGS}")
    num_hypotheses = int(num_hypotheses)
    dtype = jnp.result_type(P.dtype, Q.dtype, jnp.float32)
    P = P.astype(dtype)
    Q = Q.astype(dtype)
    tau_sq = jnp.asarray(threshold, dtype) ** 2

    valid = valid & jnp.all(jnp.isfinite(P), axis=1) & jnp.all(jnp.isfinite(Q), axis=1)
    P = jnp.where(valid[:, None], P, 0.0)
    Q = jnp.where(valid[:, None], Q, 0.0)
    n_valid = jnp.sum(valid)
    inv_n = 1.0 / jnp.maximum(n_valid, 1).astype(dtype)
    p_bar = jnp.sum(P, axis=0) * inv_n
    q_bar = jnp.sum(Q, axis=0) * inv_n
    Pc = jnp.where(valid[:, None], P - p_bar, 0.0)
    Qc = jnp.where(valid[:, None], Q - q_bar, 0.0)
    vf = valid.astype(dtype)

    # Minimal samples and their closed-form fits (in centred coordinates).
    idx = sample_triples(key, valid, num_hypotheses)  # (H, 3)
    Rh, th, good = jax.vmap(triangle_fit, in_axes=(0, 0, None))(Pc[idx], Qc[idx], min_sample_sine)
    # The fits are stored ((B, H, 12) floats) before scoring: fused into the scoring
    # reduction, XLA would recompute each fit's tail once per point (× N).
    Rh, th = jax.lax.optimization_barrier((Rh, th))

    # MSAC score of every hypothesis (see score_hypotheses for the two forms).
    cost = jnp.where(good, score_hypotheses(Rh, th, Pc, Qc, vf, tau_sq, scoring), jnp.inf)
    best = jnp.argmin(cost)
    any_good = jnp.any(good)
    R, t, best_cost = Rh[best], th[best], cost[best]

    # Local optimisation, then the final refit (the same guarded step once more). The moments
    # of the current pose's inlier set ride along: a rejected refit keeps them, and refitting
    # the unchanged set gives the unchanged fit, as recomputing it from the pose would.
    _, moments = _evaluate(R, t, Pc, Qc, valid, vf, tau_sq)

    def refit(_, carry):
        R, t, best_cost, moments, _ = carry
        fit = kabsch_from_moments(moments, method=method)
        c_new, m_new = _evaluate(fit.pose.R, fit.pose.t, Pc, Qc, valid, vf, tau_sq)
        accept = fit.ok & (c_new <= best_cost)
        R = jnp.where(accept, fit.pose.R, R)
        t = jnp.where(accept, fit.pose.t, t)
        best_cost = jnp.where(accept, c_new, best_cost)
        return R, t, best_cost, jnp.where(accept, m_new, moments), fit.ok

    # A loop of known trip count: one copy of the solver in the program (written out, the
    # step compiled too long on an H100; as a loop each round costs a predicate copy there).
    carry = (R, t, best_cost, moments, jnp.zeros((), bool))
    R, t, best_cost, moments, fit_ok = jax.lax.fori_loop(
        0, int(lo_iterations) + 1, refit, carry, unroll=bool(unroll)
    )
    # fit_ok: the last (final) refit's inlier set is non-degenerate

    R, t = jax.lax.optimization_barrier((R, t))
    r2_fin = _residuals_sq(R, t, Pc, Qc)
    inliers = valid & (r2_fin < tau_sq)
    num = jnp.sum(inliers).astype(jnp.int32)
    rms = jnp.sqrt(jnp.sum(jnp.where(inliers, r2_fin, 0.0)) / jnp.maximum(num, 1).astype(dtype))
    ok = (n_valid >= 3) & any_good & fit_ok & (num >= jnp.maximum(min_inliers, 3))
    # Back to the original coordinates: q = R (p̃ + p̄) + t̃ + q̄.
    t_world = t + q_bar - (R[:, 0] * p_bar[0] + R[:, 1] * p_bar[1] + R[:, 2] * p_bar[2])
    pose = Pose(
        jnp.where(ok, R, jnp.eye(3, dtype=dtype)), jnp.where(ok, t_world, jnp.zeros(3, dtype))
    )
    return RansacResult(
        pose=pose,
        inliers=inliers & ok,
        num_inliers=jnp.where(ok, num, 0),
        rms=jnp.where(ok, rms, 0.0),
        ok=ok,
    )
