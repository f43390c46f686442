"""The input map ``q̇ = M u`` (paper eq. 1), fitted by least squares, and its analytic form.

Model: ``(q_{k+1} − q_k)/dt = M u_k`` with ``u_k`` held between samples k and k+1. The fit is
an ordinary (optionally Huber-robust, IRLS) least-squares problem on the stacked samples,
solved in equilibrated coordinates (each input column scaled to unit RMS) so that the reported
condition number measures how independent the inputs were, not their units. Optional
smoothing applies the same moving average to both sides, which leaves the linear relation
intact (a time-invariant filter commutes with a constant M) while averaging out pose noise —
the "filtered suitably" of the paper (Section II-A, ref. [15]).

Two forms: ``fit_input_map`` for concrete ``q (T+1, d)``, and ``fit_input_map_masked`` on the
fixed (6,)-layout with masks (identity on inactive rows/columns) so it vmaps across worlds
that discovered different dimensions.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass, replace
from kpservo.geometry import so3
from kpservo.geometry.smallmat import lstsq, thin_svd

DEFAULT_MAX_COND = 100.0  # on equilibrated inputs; random independent inputs give ≈ 1–3
_IRLS_ITERS = 20


@pytree_dataclass
class InputMapFit:
    """Result of an input-map fit.

    Attributes:
        M: (d, m) input map, q̇ = M u (q units per second per input unit). In the masked form
            (6, 6) with identity on inactive diagonal entries and zeros elsewhere off-block.
        cond: () condition number of the equilibrated (unit-RMS columns) input matrix over the
            active inputs; inf when an input was never excited.
        rank: () int32, numerical rank of the active inputs.
        singular_values: (m,) singular values of the equilibrated inputs / √n (active inputs;
            1 for inactive ones).
        residual_rms: () RMS of the q̇ residual over active entries and used samples (q/s).
        relative_residual: () ‖residual‖ / ‖q̇‖ over active entries (0 = perfect fit).
        num_samples: () number of samples used (after smoothing and validity).
        ok: () bool: full rank, cond ≤ max_cond, enough samples, finite M.
    """

    M: jnp.ndarray
    cond: jnp.ndarray
    rank: jnp.ndarray
    singular_values: jnp.ndarray
    residual_rms: jnp.ndarray
    relative_residual: jnp.ndarray
    num_samples: jnp.ndarray
    ok: jnp.ndarray


def _moving_average(x: jnp.ndarray, window: int) -> jnp.ndarray:
    """(T, c) -> (T − window + 1, c), box filter along time ('valid' part only)."""
    c = jnp.cumsum(jnp.concatenate([jnp.zeros((1,) + x.shape[1:], x.dtype), x]), axis=0)
    return (c[window:] - c[:-window]) / window


def _fit_core(
    Y: jnp.ndarray,
    U: jnp.ndarray,
    w: jnp.ndarray,
    mask_y: jnp.ndarray,
    mask_u: jnp.ndarray,
    *,
    robust: bool,
    huber_delta: float | None,
    max_cond: float,
    min_samples: int,
    rank_tol: float,
) -> InputMapFit:
    """Weighted LS  Y ≈ U Mᵀ  with masks. Y: (n, d), U: (n, m), w: (n,) ∈ [0, 1]."""
    mask_y = mask_y.astype(Y.dtype)
    mask_u = mask_u.astype(U.dtype)
    # where, not a product: inactive entries may hold NaN/inf (0 · NaN is NaN).
    Y = jnp.where(mask_y > 0, Y, 0.0)
    U = jnp.where(mask_u > 0, U, 0.0)
    n = jnp.maximum(jnp.sum(w > 0), 1)
    # Equilibrate input columns (unit weighted RMS); a column never excited keeps scale 1 and
    # shows up as a zero singular value.
    col_rms = jnp.sqrt(jnp.sum(w[:, None] * U**2, axis=0) / n)
    scale = jnp.where(col_rms > 0, col_rms, 1.0)
    Ue = U / scale
    inactive = jnp.diag(1.0 - mask_u)  # (m, m): pins coefficients of inactive inputs to 0

    def solve(weights):
        sw = jnp.sqrt(weights)[:, None]
        A = jnp.concatenate([sw * Ue / jnp.sqrt(n), inactive])
        B = jnp.concatenate([sw * Y / jnp.sqrt(n), jnp.zeros((U.shape[1], Y.shape[1]), Y.dtype)])
        return lstsq(A, B)  # (m, d) = (M D)ᵀ in equilibrated inputs (thin_svd, no library)

    X = solve(w)
    if robust:
        # IRLS for the Huber loss on per-sample residual norms (Huber 1964; weights
        # min(1, δ/‖r‖)); δ defaults to 2 × the median residual norm (≈ 3σ for Gaussian
        # noise in 2–3 dimensions), re-estimated each iteration.
        def body(_, X):
            r = jnp.linalg.norm(Y - Ue @ X, axis=1)
            med = jnp.nanmedian(jnp.where(w > 0, r, jnp.nan))
            med = jnp.where(jnp.isnan(med), 0.0, med)  # no used sample: NaN would poison M
            delta = 2.0 * med if huber_delta is None else jnp.asarray(huber_delta, Y.dtype)
            delta = jnp.maximum(delta, 1e-12)
            hw = jnp.minimum(1.0, delta / jnp.maximum(r, 1e-30))
            return solve(w * hw)

        X = jax.lax.fori_loop(0, _IRLS_ITERS, body, X)

    M = (X / scale[:, None]).T * mask_y[:, None] * mask_u[None, :]
    resid = (Y - U @ M.T) * w[:, None]
    n_act_y = jnp.maximum(jnp.sum(mask_y), 1.0)
    residual_rms = jnp.sqrt(jnp.sum(resid**2) / (n * n_act_y))
    y_norm = jnp.sqrt(jnp.sum((Y * w[:, None]) ** 2))
    relative = jnp.sqrt(jnp.sum(resid**2)) / jnp.maximum(y_norm, 1e-30)

    # Conditioning of the active inputs: data rows scaled 1/√n give unit-norm active columns;
    # the appended identity rows give inactive columns singular value 1 (orthogonal to the rest).
    A_w = jnp.concatenate([jnp.sqrt(w)[:, None] * Ue / jnp.sqrt(n), inactive])
    sv = thin_svd(A_w)[1]
    smax = jnp.max(sv)
    smin = jnp.min(sv)
    cond = jnp.where(smin > rank_tol * smax, smax / jnp.where(smin > 0, smin, 1.0), jnp.inf)
    rank_all = jnp.sum(sv > rank_tol * smax)
    n_inactive = jnp.sum(1.0 - mask_u).astype(jnp.int32)
    rank = (rank_all - n_inactive).astype(jnp.int32)
    n_active_u = jnp.sum(mask_u).astype(jnp.int32)
    ok = (rank == n_active_u) & (cond <= max_cond) & (n >= min_samples) & jnp.all(jnp.isfinite(M))
    return InputMapFit(
        M=M,
        cond=cond,
        rank=rank,
        singular_values=sv[: U.shape[1]],
        residual_rms=residual_rms,
        relative_residual=relative,
        num_samples=n.astype(jnp.int32),
        ok=ok,
    )


def _check(q, u, dt, smoothing):
    q = jnp.asarray(q)
    u = jnp.asarray(u)
    if q.ndim != 2 or u.ndim != 2:
        raise ValueError(f"q must be (T+1, d) and u (T, m), got {q.shape} and {u.shape}")
    T = u.shape[0]
    if q.shape[0] != T + 1:
        raise ValueError(
            f"q must have one more sample than u (u_k acts between q_k and q_k+1): "
            f"q {q.shape}, u {u.shape}"
        )
    if isinstance(dt, (int, float)) and not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if smoothing and smoothing > T:
        raise ValueError(f"smoothing window {smoothing} longer than the sequence ({T})")
    dtype = jnp.result_type(q.dtype, u.dtype, jnp.float32)
    return q.astype(dtype), u.astype(dtype)


def _prepare(q, u, dt, valid, smoothing):
    """-> q̇ samples Y (n, d), inputs U (n, m), weights w (n,)."""
    dtype = q.dtype
    T = u.shape[0]
    Y = (q[1:] - q[:-1]) / dt
    w = jnp.ones(T, dtype) if valid is None else jnp.asarray(valid).reshape(T).astype(dtype)
    # Unused steps may hold NaN/inf (a lost frame): zero them before any product with w.
    use = w > 0
    Y = jnp.where(use[:, None], Y, 0.0)
    u = jnp.where(use[:, None], u, 0.0)
    if smoothing and smoothing > 1:
        Y = _moving_average(Y * w[:, None], smoothing)
        U = _moving_average(u * w[:, None], smoothing)
        # a smoothed sample is used only if its whole window was valid
        w = (_moving_average(w[:, None], smoothing)[:, 0] > 1.0 - 1e-6).astype(dtype)
        return Y, U, w
    return Y, u, w


_STATIC = ("smoothing", "robust", "huber_delta", "max_cond", "min_samples", "rank_tol")


@partial(jax.jit, static_argnames=_STATIC)
def _report(q, u, dt, valid, *, smoothing, robust, huber_delta, max_cond, min_samples, rank_tol):
    Y, U, w = _prepare(q, u, dt, valid, smoothing)
    d, m = Y.shape[1], U.shape[1]
    return _fit_core(
        Y,
        U,
        w,
        jnp.ones(d, bool),
        jnp.ones(m, bool),
        robust=robust,
        huber_delta=huber_delta,
        max_cond=max_cond,
        min_samples=2 * m if min_samples is None else min_samples,
        rank_tol=rank_tol,
    )


@partial(jax.jit, static_argnames=_STATIC)
def _report_masked(
    q, u, mask, dt, valid, *, smoothing, robust, huber_delta, max_cond, min_samples, rank_tol
):
    Y, U, w = _prepare(q, u, dt, valid, smoothing)
    fit = _fit_core(
        Y,
        U,
        w,
        mask,
        mask,
        robust=robust,
        huber_delta=huber_delta,
        max_cond=max_cond,
        min_samples=0,  # checked below against the active count, which may be traced
        rank_tol=rank_tol,
    )
    need = 2 * jnp.sum(mask) if min_samples is None else min_samples
    M = fit.M + jnp.diag(jnp.where(mask, 0.0, 1.0).astype(fit.M.dtype))
    return replace(fit, M=M, ok=fit.ok & (fit.num_samples >= need))


def _options(
    smoothing: int = 0,
    robust: bool = False,
    huber_delta: float | None = None,
    max_cond: float = DEFAULT_MAX_COND,
    min_samples: int | None = None,
    rank_tol: float = 1e-5,
) -> dict:
    """The fit options (documented at ``fit_input_map_report``) with their defaults, as plain
    values (static under jit); an unknown option raises TypeError with its name."""
    return dict(
        smoothing=int(smoothing or 0),
        robust=bool(robust),
        huber_delta=None if huber_delta is None else float(huber_delta),
        max_cond=float(max_cond),
        min_samples=None if min_samples is None else int(min_samples),
        rank_tol=float(rank_tol),
    )


def fit_input_map_report(
    q: jnp.ndarray,
    u: jnp.ndarray,
    dt: float,
    *,
    valid: jnp.ndarray | None = None,
    **options,
) -> InputMapFit:
    """Least-squares fit of ``(q_{k+1} − q_k)/dt = M u_k`` with diagnostics (jittable).

    Args:
        q: (T+1, d) configurations (m for q_t entries, rad for q_r entries).
        u: (T, m) inputs; u_k acts between q_k and q_{k+1}.
        dt: sampling interval, seconds.
        valid: (T,) bool, steps to use (both ends valid); default all. Unused steps (and a
            q sample whose both steps are unused) may hold NaN/inf; used ones may not (then
            ``M`` is not finite and ``ok`` is False).

    Options (keywords):
        smoothing: moving-average window (steps) applied to both q̇ and u; 0/1 = none.
        robust: Huber loss by IRLS (``huber_delta`` in q/s; default 2 × median residual norm).
        max_cond: largest acceptable condition number of the equilibrated inputs.
        min_samples: fewest samples for ``ok`` (default 2·m: at least twice the unknowns per row).
        rank_tol: relative singular-value tolerance for the rank (default 1e-5).

    Returns:
        InputMapFit with ``M`` (d, m).
    """
    opts = _options(**options)
    q, u = _check(q, u, dt, opts["smoothing"])
    return _report(q, u, dt, valid, **opts)


def fit_input_map(q: jnp.ndarray, u: jnp.ndarray, dt: float, **kwargs) -> jnp.ndarray:
    """``M`` (d, m) of ``q̇ = M u``; raises ValueError if the excitation cannot identify it.

    q: (T+1, d), u: (T, m), dt seconds; keyword options as ``fit_input_map_report``. Checks
    happen outside jit only (under jit the M is returned unchecked: use the report there).
    """
    fit = fit_input_map_report(q, u, dt, **kwargs)
    try:
        ok = bool(fit.ok)
    except jax.errors.ConcretizationTypeError:  # traced: no Python-level check possible
        return fit.M
    if not ok:
        m = jnp.asarray(u).shape[1]
        min_samples = kwargs.get("min_samples") or 2 * m
        max_cond = kwargs.get("max_cond", DEFAULT_MAX_COND)
        reasons = []
        if int(fit.num_samples) < min_samples:
            reasons.append(f"too short: {int(fit.num_samples)} samples < {min_samples}")
        if int(fit.rank) < m:
            reasons.append(f"rank deficient: rank {int(fit.rank)} < {m} inputs")
        if not float(fit.cond) <= max_cond:
            reasons.append(f"ill-conditioned: cond {float(fit.cond):.3g} > {max_cond:.3g}")
        if not bool(jnp.all(jnp.isfinite(fit.M))):
            reasons.append("non-finite M (NaN/inf in q or u?)")
        raise ValueError(
            "excitation too poor to identify the input map: "
            + "; ".join(reasons or ["unknown"])
            + " — excite every input independently over more steps"
        )
    return fit.M


def fit_input_map_masked(
    q: jnp.ndarray,
    u: jnp.ndarray,
    mask: jnp.ndarray,
    dt: float,
    *,
    valid: jnp.ndarray | None = None,
    **options,
) -> InputMapFit:
    """Fixed-shape fit for batches (vmap over worlds with different discovered dimensions).

    q: (T+1, 6) configurations in the ConfigSpace layout, u: (T, 6) inputs laid out in the same
    slots (inputs of inactive slots ignored), mask: (6,) bool (``ConfigSpace.mask``), dt
    seconds. Returns InputMapFit with M (6, 6): the fitted block on active rows × active
    columns, identity on inactive diagonal entries, zeros elsewhere (so ``M⁻¹`` exists and
    leaves inactive slots at 0). Options as ``fit_input_map_report``; ``min_samples`` defaults
    to 2 × the number of active inputs.
    """
    opts = _options(**options)
    q, u = _check(q, u, dt, opts["smoothing"])
    if q.shape[1] != 6 or u.shape[1] != 6:
        raise ValueError(f"masked fit expects q (T+1, 6) and u (T, 6), got {q.shape}, {u.shape}")
    mask = jnp.asarray(mask).reshape(6).astype(bool)
    return _report_masked(q, u, mask, dt, valid, **opts)


def embed_input_map(M: jnp.ndarray, d_t: int, d_r: int) -> jnp.ndarray:
    """Concrete (d, d) map (q = [q_t (d_t); q_r (d_r)], inputs in the same order) -> (6, 6) in
    the masked layout: identity on inactive diagonal entries. Outside jit (d_t, d_r ints)."""
    d = d_t + d_r
    if M.shape != (d, d):
        raise ValueError(f"M must be ({d}, {d}) for d_t={d_t}, d_r={d_r}, got {M.shape}")
    slots = jnp.array(list(range(d_t)) + [3 + i for i in range(d_r)])
    out = jnp.eye(6, dtype=M.dtype)
    out = out.at[slots[:, None], slots[None, :]].set(M)
    return out


def analytic_input_map(
    axes_t: jnp.ndarray,
    axes_r: jnp.ndarray,
    R_QF: jnp.ndarray,
    t_QF: jnp.ndarray,
    *,
    lift_t: jnp.ndarray | None = None,
    lift_r: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Eq. (1) of the paper, reordered to q = [q_t; q_r] and u = [ν'; ω'] (translation first).

    With B = axes_tᵀ, A = axes_rᵀ and the lifts B⁺ = lift_t, A⁺ = lift_r (defaults: the axes
    themselves, the paper's minimum-norm pseudo-inverse of an orthonormal projection):

        M = [[ B R B⁺,  B [t]× R A⁺ ],
             [   0,        A R A⁺   ]]

    axes_t: (3, d_t), axes_r: (3, d_r) configuration axes (columns, camera frame);
    R_QF: (3, 3), t_QF: (3,) metres, the transform from the input frame F to Q;
    lift_t: (3, d_t), lift_r: (3, d_r) input directions in F (per unit input).
    Returns M: (d_t + d_r, d_t + d_r).
    """
    d_t, d_r = axes_t.shape[1], axes_r.shape[1]
    assert axes_t.shape == (3, d_t) and axes_r.shape == (3, d_r), (axes_t.shape, axes_r.shape)
    assert R_QF.shape == (3, 3) and t_QF.shape == (3,), (R_QF.shape, t_QF.shape)
    L_t = axes_t if lift_t is None else lift_t
    L_r = axes_r if lift_r is None else lift_r
    assert L_t.shape == (3, d_t) and L_r.shape == (3, d_r), (L_t.shape, L_r.shape)
    tt = axes_t.T @ R_QF @ L_t
    tr = axes_t.T @ so3.hat(t_QF) @ R_QF @ L_r
    rr = axes_r.T @ R_QF @ L_r
    top = jnp.concatenate([tt, tr], axis=1)
    bottom = jnp.concatenate([jnp.zeros((d_r, d_t), tt.dtype), rr], axis=1)
    return jnp.concatenate([top, bottom], axis=0)
