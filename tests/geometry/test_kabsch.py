"""Weighted Kabsch–Umeyama against a NumPy float64 SVD reference and SciPy align_vectors.

Matrix in the style of PyTorch3D's ``test_points_alignment.py``: n ∈ {3, 4, 100}, uniform or
random weights with zeros, generic / planar (reflection-prone) / mirrored data, with and
without scale, for every rotation solver.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from geometry_refs import kabsch_reference, random_rotation, rotation_error_deg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation as SciRot

from kpservo.geometry import Pose, kabsch_umeyama
from kpservo.geometry.kabsch import METHODS


@functools.cache
def _jitted(method, with_scale):
    return jax.jit(lambda P, Q, w: kabsch_umeyama(P, Q, w, with_scale=with_scale, method=method))


def _fit(P, Q, w=None, with_scale=False, method="horn_power"):
    w = np.ones(len(P)) if w is None else w
    f = _jitted(method, with_scale)
    return f(jnp.asarray(P, jnp.float32), jnp.asarray(Q, jnp.float32), jnp.asarray(w, jnp.float32))


def _cost(R, t, s, P, Q, w):
    d = Q - (s * P @ np.asarray(R, np.float64).T + np.asarray(t, np.float64))
    return float(np.sum(w * np.sum(d * d, axis=1)))


def _make(n, kind, rng, with_scale):
    P = rng.normal(size=(n, 3))
    if kind == "planar":  # rank-2 covariance: U Vᵀ alone may be a reflection
        P[:, 2] = 0.0
    R = random_rotation(rng)
    s = rng.uniform(0.5, 2.0) if with_scale else 1.0
    Q = s * P @ R.T + rng.normal(size=3)
    if kind == "mirrored":  # the best orthogonal map is a reflection; SO(3) must be kept
        Q = Q * np.array([1.0, 1.0, -1.0])
    Q = Q + 0.01 * rng.normal(size=Q.shape)
    return P, Q


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("with_scale", [False, True])
@pytest.mark.parametrize("kind", ["generic", "planar", "mirrored"])
@pytest.mark.parametrize("weighting", ["uniform", "random_with_zeros"])
@pytest.mark.parametrize("n", [3, 4, 100])
def test_matches_float64_reference(n, weighting, kind, with_scale, method):
    rng = np.random.default_rng([n, len(kind), int(with_scale), len(weighting)])
    for _ in range(8):
        P, Q = _make(n, kind, rng, with_scale)
        if weighting == "uniform" or n == 3:
            w = np.ones(n)
        else:
            w = rng.uniform(0.1, 2.0, size=n)
            w[rng.permutation(n)[: n // 4]] = 0.0
        R_ref, t_ref, s_ref = kabsch_reference(P, Q, w, with_scale)
        res = _fit(P, Q, w, with_scale, method)
        R = np.asarray(res.pose.R, np.float64)
        assert bool(res.ok)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
        # The LS optimum: never worse than the float64 reference beyond float32 rounding.
        c_ref = _cost(R_ref, t_ref, s_ref, P, Q, w)
        c = _cost(R, res.pose.t, float(res.scale), P, Q, w)
        assert c <= c_ref * (1 + 1e-4) + 1e-6
        if n > 4 or kind == "generic":  # well-conditioned: the argmin itself agrees
            assert rotation_error_deg(R, R_ref) < 0.02
            np.testing.assert_allclose(res.pose.t, t_ref, atol=2e-4)
            assert float(res.scale) == pytest.approx(s_ref, rel=1e-4)
        expected_rms = np.sqrt(c_ref / w.sum())
        assert float(res.rms) == pytest.approx(expected_rms, rel=1e-3, abs=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_matches_scipy_align_vectors(method):
    rng = np.random.default_rng(11)
    for _ in range(10):
        P, Q = _make(30, "generic", rng, False)
        w = rng.uniform(0.1, 1.0, size=30)
        res = _fit(P, Q, w, method=method)
        wn = w / w.sum()
        Pc, Qc = P - wn @ P, Q - wn @ Q
        rot, _ = SciRot.align_vectors(Qc, Pc, weights=w)  # argmin Σ w‖Qc − C Pc‖²
        assert rotation_error_deg(res.pose.R, rot.as_matrix()) < 0.02


def test_exact_recovery_float32():
    rng = np.random.default_rng(1)
    for _ in range(20):
        P = rng.uniform(-0.3, 0.3, size=(50, 3)) + np.array([0, 0, 1.0])
        R = random_rotation(rng)
        t = rng.normal(size=3) * 0.1
        res = _fit(P, P @ R.T + t)
        assert rotation_error_deg(res.pose.R, R) < 2e-3
        np.testing.assert_allclose(res.pose.t, t, atol=1e-5)
        assert float(res.rms) < 1e-5


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_inputs_are_finite_and_flagged(method):
    rng = np.random.default_rng(2)
    P = rng.normal(size=(10, 3))
    Q = P + 1.0
    cases = {
        "no_weight": (P, Q, np.zeros(10)),
        "two_points": (P, Q, np.r_[1.0, 1.0, np.zeros(8)]),
        "collinear_P": (np.outer(np.arange(10.0), [1, 2, 3]), Q, np.ones(10)),
        "collinear_Q": (P, np.outer(np.arange(10.0), [1, -1, 0]), np.ones(10)),
        "coincident": (np.ones((10, 3)), np.zeros((10, 3)), np.ones(10)),
    }
    for name, (p, q, w) in cases.items():
        for with_scale in (False, True):
            res = _fit(p, q, w, with_scale, method)
            leaves = jax.tree_util.tree_leaves(res)
            assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves), name
            assert not bool(res.ok), name
            assert np.linalg.det(np.asarray(res.pose.R, np.float64)) == pytest.approx(1.0, abs=1e-4)


def test_nan_in_zero_weight_rows_does_not_leak():
    rng = np.random.default_rng(3)
    P, Q = _make(20, "generic", rng, False)
    w = np.ones(20)
    w[[2, 7, 11]] = 0.0
    clean = _fit(P, Q, w)
    P2, Q2 = P.copy(), Q.copy()
    P2[2] = np.nan
    Q2[7] = np.inf
    P2[11] = [np.nan, -np.inf, 1e30]
    dirty = _fit(P2, Q2, w)
    for a, b in zip(jax.tree_util.tree_leaves(clean), jax.tree_util.tree_leaves(dirty)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Non-finite rows with positive weight are dropped the same way.
    w2 = w.copy()
    w2[[2, 7, 11]] = 1.0
    dropped = _fit(P2, Q2, w2)
    np.testing.assert_allclose(dropped.pose.R, clean.pose.R, atol=1e-6)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="P and Q"):
        kabsch_umeyama(jnp.zeros((5, 3)), jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="weights"):
        kabsch_umeyama(jnp.zeros((5, 3)), jnp.zeros((5, 3)), jnp.ones(4))
    with pytest.raises(ValueError, match="method"):
        kabsch_umeyama(jnp.zeros((5, 3)), jnp.zeros((5, 3)), method="qr")


def test_gradient_finite_at_identity_and_matches_svd():
    rng = np.random.default_rng(4)
    P = jnp.asarray(rng.normal(size=(20, 3)), jnp.float32)
    target = jnp.asarray(random_rotation(rng), jnp.float32)

    def loss(Q, method):
        return jnp.sum(kabsch_umeyama(P, Q, method=method).pose.R * target)

    # Eager, not jitted: horn_power is ~10^4 scalar ops written out (20 squarings of a 4×4),
    # whose gradient XLA takes minutes to compile on a CPU and an eager pass a second to run.
    g_id = jax.grad(loss)(P, "horn_power")  # Q = P: R = I
    assert np.all(np.isfinite(np.asarray(g_id)))
    Q = P @ target.T + 0.05 * jnp.asarray(rng.normal(size=(20, 3)), jnp.float32)
    g_pow = jax.grad(loss)(Q, "horn_power")
    g_svd = jax.grad(loss)(Q, "svd")
    np.testing.assert_allclose(g_pow, g_svd, atol=2e-3 * float(jnp.abs(g_svd).max()))


def test_vmap_matches_loop():
    rng = np.random.default_rng(5)
    Ps, Qs = zip(*[_make(12, "generic", rng, False) for _ in range(6)])
    Ps = jnp.asarray(np.stack(Ps), jnp.float32)
    Qs = jnp.asarray(np.stack(Qs), jnp.float32)
    batched = jax.jit(jax.vmap(kabsch_umeyama))(Ps, Qs)
    for i in range(6):
        single = _fit(np.asarray(Ps[i]), np.asarray(Qs[i]))
        np.testing.assert_allclose(batched.pose.R[i], single.pose.R, atol=1e-6)


_pt = st.floats(-1.0, 1.0, allow_nan=False, width=32)
_cloud = st.lists(st.tuples(_pt, _pt, _pt), min_size=6, max_size=12)


def _well_spread(P):
    Pc = P - P.mean(0)
    return np.linalg.svd(Pc, compute_uv=False)[1] > 0.2


@settings(max_examples=40, deadline=None)
@given(_cloud, st.randoms(use_true_random=False), st.integers(0, 2**31 - 1))
def test_invariance_and_equivariance_property(cloud, rnd, seed):
    P = np.asarray(cloud, np.float64)
    if not _well_spread(P):
        return
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    Q = P @ R.T + rng.normal(size=3) + 0.02 * rng.normal(size=P.shape)
    base = _fit(P, Q)
    # Point order does not matter.
    perm = np.asarray(rnd.sample(range(len(P)), len(P)))
    permuted = _fit(P[perm], Q[perm])
    assert rotation_error_deg(base.pose.R, permuted.pose.R) < 0.01
    np.testing.assert_allclose(base.pose.t, permuted.pose.t, atol=2e-5)
    # Shared motions: Q ↦ G Q and P ↦ H P give G ∘ X ∘ H⁻¹.
    G = Pose(jnp.asarray(random_rotation(rng)), jnp.asarray(rng.normal(size=3)))
    H = Pose(jnp.asarray(random_rotation(rng)), jnp.asarray(rng.normal(size=3)))
    moved = _fit(np.asarray(H.apply(P)), np.asarray(G.apply(Q)))
    expected = G @ base.pose @ H.inverse()
    assert rotation_error_deg(moved.pose.R, expected.R) < 0.01
    np.testing.assert_allclose(moved.pose.t, expected.t, atol=5e-5)


def test_fit_from_moments_equals_kabsch_umeyama_on_masks():
    """kabsch_from_moments(Σ w · point_moments) is kabsch_umeyama(P, Q, w) for 0/1 masks,
    degenerate masks (< 3 points, collinear) included."""
    from kpservo.geometry.kabsch import kabsch_from_moments, point_moments

    rng = np.random.default_rng(5)
    for trial in range(6):
        n = 50
        P = rng.normal(size=(n, 3)) * 0.1
        R = random_rotation(rng)
        Q = P @ R.T + 0.05 + 0.002 * rng.normal(size=(n, 3))
        w = (rng.random(n) < 0.6).astype(np.float32)
        if trial == 4:
            w[:] = 0
            w[:2] = 1
        if trial == 5:
            P[:, 1:] = 0.0  # collinear P
        P, Q = jnp.asarray(P, jnp.float32), jnp.asarray(Q, jnp.float32)
        ref = kabsch_umeyama(P, Q, jnp.asarray(w))
        got = jax.jit(lambda P, Q, w: kabsch_from_moments(
            jnp.sum(w[:, None] * point_moments(P, Q), axis=0)))(P, Q, jnp.asarray(w))  # fmt: skip
        assert bool(got.ok) == bool(ref.ok), trial
        if bool(ref.ok):
            np.testing.assert_allclose(np.asarray(got.R), np.asarray(ref.R), atol=5e-5)
            np.testing.assert_allclose(np.asarray(got.t), np.asarray(ref.t), atol=5e-5)
            np.testing.assert_allclose(float(got.rms), float(ref.rms), rtol=1e-2, atol=1e-5)
