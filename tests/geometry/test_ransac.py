"""ransac_kabsch: recovery over many seeds up to 60 % outliers, every degenerate input,
NaN in invalid slots, determinism, jit and vmap."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from geometry_refs import kabsch_reference, random_rotation, rotation_error_deg

from kpservo.geometry import ransac_kabsch
from kpservo.geometry.ransac import sample_triples, triangle_fit

NOISE = 0.002  # m
TAU = 0.01  # m, ≈ 3.5 σ of ‖n_q − R n_p‖ for σ = 2 mm per axis


N_SMALL = 40  # one shape for the single-problem tests: one compilation shared by all


@functools.cache
def _solver(batched=False):
    def f(key, P, Q, valid, min_inliers=6):
        return ransac_kabsch(
            key, P, Q, valid, num_hypotheses=128, threshold=TAU, min_inliers=min_inliers
        )

    return jax.jit(jax.vmap(f) if batched else f)


def _problem(rng, n, outlier_ratio, noise=NOISE):
    P = rng.uniform(-0.15, 0.15, size=(n, 3)) + np.array([0.0, 0.0, 1.0])
    R = random_rotation(rng)
    t = rng.normal(size=3) * 0.1
    Q = P @ R.T + t + noise * rng.normal(size=(n, 3))
    out = np.zeros(n, bool)
    out[rng.permutation(n)[: int(round(outlier_ratio * n))]] = True
    Q[out] = rng.uniform(-0.3, 0.3, size=(out.sum(), 3)) + t + np.array([0.0, 0.0, 1.0])
    return P, Q, R, t, out


@pytest.mark.parametrize("outlier_ratio", [0.0, 0.3, 0.6])
def test_recovers_pose_over_many_seeds(outlier_ratio):
    rng = np.random.default_rng(int(outlier_ratio * 100))
    B, n = 40, N_SMALL * 2
    probs = [_problem(rng, n, outlier_ratio) for _ in range(B)]
    P = jnp.asarray(np.stack([p[0] for p in probs]), jnp.float32)
    Q = jnp.asarray(np.stack([p[1] for p in probs]), jnp.float32)
    valid = jnp.ones((B, n), bool)
    keys = jax.random.split(jax.random.key(0), B)
    res = _solver(batched=True)(keys, P, Q, valid)
    assert np.all(np.asarray(res.ok))
    for i, (Pn, Qn, R, t, out) in enumerate(probs):
        inl = np.asarray(res.inliers[i])
        # Oracle: float64 Kabsch on the true inliers.
        R_or, t_or, _ = kabsch_reference(Pn[~out], Qn[~out])
        err = rotation_error_deg(res.pose.R[i], R)
        err_or = rotation_error_deg(R_or, R)
        assert err < max(3 * err_or, 0.2), (i, err, err_or)
        # t couples to R through the 1 m lever arm, so compare with the oracle's error.
        t_err = np.linalg.norm(np.asarray(res.pose.t[i]) - t)
        assert t_err < max(3 * np.linalg.norm(t_or - t), 0.003), (i, t_err)
        assert not np.any(inl & out & (np.linalg.norm(Qn - Pn @ R.T - t, axis=1) > 2 * TAU))
        assert inl[~out].mean() > 0.95
        assert int(res.num_inliers[i]) == inl.sum()
        r = np.linalg.norm(
            Qn[inl] - Pn[inl] @ np.asarray(res.pose.R[i]).T - np.asarray(res.pose.t[i]), axis=1
        )
        assert float(res.rms[i]) == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-3)
        assert np.all(r < TAU * 1.0001)


def _assert_failed(res, n):
    leaves = jax.tree_util.tree_leaves(res)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    assert not bool(res.ok)
    np.testing.assert_array_equal(res.pose.R, np.eye(3))
    np.testing.assert_array_equal(res.pose.t, np.zeros(3))
    assert int(res.num_inliers) == 0 and not np.any(res.inliers)
    assert res.inliers.shape == (n,)


def test_degenerate_inputs_fail_cleanly():
    rng = np.random.default_rng(7)
    n = N_SMALL
    P, Q, *_ = _problem(rng, n, 0.0)
    key = jax.random.key(1)
    f = functools.partial(_solver(), min_inliers=3)
    P32, Q32 = jnp.asarray(P, jnp.float32), jnp.asarray(Q, jnp.float32)
    # All invalid (and NaN there).
    nanP = jnp.full((n, 3), jnp.nan)
    _assert_failed(f(key, nanP, nanP, jnp.zeros(n, bool)), n)
    # Two valid points.
    two = jnp.zeros(n, bool).at[jnp.array([3, 17])].set(True)
    _assert_failed(f(key, P32, Q32, two), n)
    # Collinear points (every sample is rejected; Kabsch would be undetermined).
    line = np.outer(np.linspace(0, 1, n), [0.3, -0.2, 0.5])
    _assert_failed(f(key, jnp.asarray(line), jnp.asarray(line + 0.1), jnp.ones(n, bool)), n)
    # No consensus: Q unrelated to P.
    Qr = jnp.asarray(rng.uniform(-1, 1, size=(n, 3)), jnp.float32)
    _assert_failed(_solver()(key, P32, Qr, jnp.ones(n, bool)), n)


def test_three_valid_points_fit_exactly_with_min_inliers_3():
    rng = np.random.default_rng(8)
    n = N_SMALL
    P, Q, R, t, _ = _problem(rng, n, 0.0, noise=0.0)
    valid = jnp.zeros(n, bool).at[jnp.array([1, 9, 14])].set(True)
    P, Q = jnp.asarray(P, jnp.float32), jnp.asarray(Q, jnp.float32)
    res = _solver()(jax.random.key(0), P, Q, valid, 3)
    assert bool(res.ok) and int(res.num_inliers) == 3
    assert rotation_error_deg(res.pose.R, R) < 0.05
    # With the default min_inliers = 6 the same input is refused.
    assert not bool(_solver()(jax.random.key(0), P, Q, valid).ok)


def test_invalid_slots_never_affect_the_result():
    rng = np.random.default_rng(9)
    n = N_SMALL
    P, Q, *_ = _problem(rng, n, 0.3)
    valid = rng.uniform(size=n) > 0.3
    key = jax.random.key(3)
    f = _solver()
    results = []
    for fill in (0.0, np.nan, np.inf, 1e30):
        P2, Q2 = P.copy(), Q.copy()
        P2[~valid] = fill
        Q2[~valid] = -fill if fill else fill
        results.append(
            f(key, jnp.asarray(P2, jnp.float32), jnp.asarray(Q2, jnp.float32), jnp.asarray(valid))
        )
    for other in results[1:]:
        for a, b in zip(jax.tree_util.tree_leaves(results[0]), jax.tree_util.tree_leaves(other)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert bool(results[0].ok)
    assert not np.any(np.asarray(results[0].inliers) & ~valid)


def test_same_key_same_answer_and_vmap_matches_single():
    rng = np.random.default_rng(10)
    P, Q, *_ = _problem(rng, N_SMALL, 0.4)
    args = (jnp.asarray(P, jnp.float32), jnp.asarray(Q, jnp.float32), jnp.ones(N_SMALL, bool))
    key = jax.random.key(42)
    a = _solver()(key, *args)
    b = _solver()(key, *args)
    c = _solver(batched=True)(key[None], *(x[None] for x in args))
    for x, y, z in zip(*(jax.tree_util.tree_leaves(r) for r in (a, b, c))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        np.testing.assert_allclose(
            np.asarray(x, np.float64), np.asarray(z[0], np.float64), atol=1e-5
        )
    assert bool(a.ok)


def test_sample_triples_distinct_valid_and_uniform():
    n = 12
    valid = jnp.asarray(np.arange(n) % 3 != 0)  # 8 valid of 12
    idx = np.asarray(jax.jit(sample_triples, static_argnums=2)(jax.random.key(0), valid, 20000))
    assert np.all(np.asarray(valid)[idx])
    assert np.all((idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2]))
    counts = np.bincount(idx.ravel(), minlength=n)[np.asarray(valid)]
    expected = 3 * 20000 / 8
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))


def test_triangle_fit_matches_three_point_kabsch_and_rejects_slivers():
    rng = np.random.default_rng(12)
    fit = jax.jit(triangle_fit, static_argnums=2)
    for _ in range(50):
        p = rng.normal(size=(3, 3))
        q = p @ random_rotation(rng).T + rng.normal(size=3) + 0.05 * rng.normal(size=(3, 3))
        R, t, good = fit(jnp.asarray(p, jnp.float32), jnp.asarray(q, jnp.float32), 0.0)
        R_ref, t_ref, _ = kabsch_reference(p, q)
        assert bool(good)
        assert rotation_error_deg(R, R_ref) < 0.05
        np.testing.assert_allclose(t, t_ref, atol=1e-3)
    sliver = jnp.array([[0.0, 0, 0], [1, 0, 0], [0.5, 0.01, 0]])
    assert not bool(fit(sliver, sliver, 0.1)[2])
    assert bool(fit(sliver, sliver, 0.01)[2])


def test_bad_arguments_raise():
    P = jnp.zeros((5, 3))
    with pytest.raises(ValueError, match="valid"):
        ransac_kabsch(jax.random.key(0), P, P, jnp.ones(5), num_hypotheses=4, threshold=0.1)
    with pytest.raises(ValueError, match="P and Q"):
        ransac_kabsch(
            jax.random.key(0), P, P[:4], jnp.ones(5, bool), num_hypotheses=4, threshold=0.1
        )


def test_fused_ransac_equals_todays_on_the_same_keys():
    """The fused RANSAC (direct residual in one reduction, moment refits) against today's
    (expanded 16-feature scoring, gathered Kabsch refits), kept verbatim in
    _ransac_reference.py: same keys, same inliers and ok, poses within float32 rounding.
    Outliers, invalid rows holding NaN, and too-few-valid problems included."""
    import _ransac_reference as ref

    rng = np.random.default_rng(11)
    B, n = 48, 64
    probs = [_problem(rng, n, r) for r in np.linspace(0.0, 0.6, B)]
    P = np.stack([p[0] for p in probs]).astype(np.float32)
    Q = np.stack([p[1] for p in probs]).astype(np.float32)
    valid = rng.random((B, n)) > 0.1
    valid[-2:, 2:] = False  # fewer than 3 valid points
    P[~valid] = np.nan
    keys = jax.random.split(jax.random.key(3), B)

    def run(fn):
        f = lambda k, p, q, v: fn(k, p, q, v, num_hypotheses=64, threshold=TAU)
        return jax.jit(jax.vmap(f))(keys, jnp.asarray(P), jnp.asarray(Q), jnp.asarray(valid))

    new, old = run(ransac_kabsch), run(ref.ransac_kabsch)
    np.testing.assert_array_equal(np.asarray(new.ok), np.asarray(old.ok))
    assert np.sum(np.asarray(old.ok)) >= B - 4
    np.testing.assert_array_equal(np.asarray(new.inliers), np.asarray(old.inliers))
    np.testing.assert_array_equal(np.asarray(new.num_inliers), np.asarray(old.num_inliers))
    np.testing.assert_allclose(np.asarray(new.pose.R), np.asarray(old.pose.R), atol=2e-5)
    np.testing.assert_allclose(np.asarray(new.pose.t), np.asarray(old.pose.t), atol=2e-5)
    np.testing.assert_allclose(np.asarray(new.rms), np.asarray(old.rms), rtol=1e-3, atol=1e-6)


def test_fused_and_expanded_scoring_agree():
    """score_fused (the GPU form: direct residual, one reduction) and score_expanded (the CPU
    form: one (H, 16) × (16, N) GEMM) give the same MSAC costs up to float32 rounding."""
    from scipy.spatial.transform import Rotation as SciRot

    from kpservo.geometry.ransac import score_expanded, score_fused

    rng = np.random.default_rng(2)
    P, Q, R, _, _ = _problem(rng, 100, 0.0)
    Pc = jnp.asarray(P - P.mean(0), jnp.float32)
    Qc = jnp.asarray(Q - Q.mean(0), jnp.float32)
    # Hypotheses around the true rotation (0–3°, 0–5 mm off): costs spread below saturation.
    small = [SciRot.from_rotvec(rng.normal(size=3) * 0.03).as_matrix() for _ in range(64)]
    Rh = jnp.asarray(np.stack([R @ d for d in small]), jnp.float32)
    th = jnp.asarray(rng.normal(size=(64, 3)) * 0.005, jnp.float32)
    vf = jnp.asarray(rng.random(100) > 0.2, jnp.float32)
    tau_sq = jnp.float32(TAU**2)
    a = np.asarray(jax.jit(score_fused)(Rh, th, Pc, Qc, vf, tau_sq))
    b = np.asarray(jax.jit(score_expanded)(Rh, th, Pc, Qc, vf, tau_sq))
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-8)
    assert np.ptp(a) > 0
