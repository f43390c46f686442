"""Small linear algebra written out as multiply-adds, against NumPy float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.geometry.smallmat import (
    lstsq,
    matmul,
    matvec,
    rows_times,
    spd_solve,
    sym3_eigvalsh,
    thin_svd,
)

_solve = jax.jit(spd_solve)
_eig = jax.jit(sym3_eigvalsh)


def test_products_match_numpy_and_broadcast():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 3, 4)).astype(np.float32)
    B = rng.normal(size=(5, 4, 2)).astype(np.float32)
    x = rng.normal(size=(5, 4)).astype(np.float32)
    np.testing.assert_allclose(matmul(jnp.asarray(A), jnp.asarray(B)), A @ B, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        matvec(jnp.asarray(A), jnp.asarray(x)), np.einsum("bij,bj->bi", A, x), atol=1e-5
    )
    P = rng.normal(size=(7, 3)).astype(np.float32)
    R = rng.normal(size=(3, 3)).astype(np.float32)
    np.testing.assert_allclose(rows_times(jnp.asarray(P), jnp.asarray(R)), P @ R.T, atol=1e-5)


@pytest.mark.parametrize("cond", [1e1, 1e4])
def test_spd_solve_matches_numpy(cond):
    rng = np.random.default_rng(int(cond))
    for _ in range(20):
        Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
        M = Q @ np.diag(np.geomspace(1.0, 1.0 / cond, 6)) @ Q.T
        b = rng.normal(size=6)
        x = np.asarray(_solve(jnp.asarray(M, jnp.float32), jnp.asarray(b, jnp.float32)))
        ref = np.linalg.solve(M, b)
        # float32 backward-stable solve: relative error ~ cond · ε
        assert np.linalg.norm(x - ref) <= 50 * cond * 1.2e-7 * np.linalg.norm(ref)


def test_spd_solve_reads_only_the_lower_triangle_and_flags_indefinite():
    M = np.diag([4.0, 3.0, 2.0, 1.0, 5.0, 6.0]).astype(np.float32)
    M_upper_junk = M + np.triu(np.full((6, 6), 7.0, np.float32), 1)
    b = np.arange(1.0, 7.0, dtype=np.float32)
    np.testing.assert_allclose(_solve(jnp.asarray(M_upper_junk), jnp.asarray(b)), b / np.diag(M))
    bad = M.copy()
    bad[3, 3] = -1.0
    assert not np.all(np.isfinite(np.asarray(_solve(jnp.asarray(bad), jnp.asarray(b)))))


def _sym(rng, eigs):
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return Q @ np.diag(eigs) @ Q.T


@pytest.mark.parametrize(
    "eigs",
    [
        (1.0, 2.0, 3.0),
        (0.0, 0.0, 1.0),  # rank 1 (collinear points)
        (0.0, 1e-3, 1.0),  # nearly collinear
        (0.0, 1.0, 1.0),  # repeated (planar isotropic)
        (2.0, 2.0, 2.0),  # isotropic
        (-1.0, 0.5, 4.0),
        (0.0, 0.0, 0.0),
    ],
)
def test_sym3_eigvalsh_matches_numpy(eigs):
    rng = np.random.default_rng(7)
    for _ in range(10):
        C = _sym(rng, np.asarray(eigs) * rng.uniform(0.01, 100.0))
        lam = np.asarray(_eig(jnp.asarray(C, jnp.float32)))
        ref = np.linalg.eigvalsh(C)
        scale = max(np.max(np.abs(ref)), 1e-30)
        assert np.all(np.isfinite(lam))
        gaps = np.diff(ref)
        if np.min(gaps) > 0.1 * scale:  # well separated: every eigenvalue to ~ε
            np.testing.assert_allclose(lam, ref, atol=2e-6 * scale)
        else:  # a (nearly) repeated pair: to ~√ε; λ_max, if simple, and the rest to ~ε
            np.testing.assert_allclose(lam, ref, atol=1e-3 * scale)
            if gaps[1] > 1e-3 * scale:  # λ_max simple
                np.testing.assert_allclose(lam[2], ref[2], atol=2e-6 * scale)
                np.testing.assert_allclose(np.trace(C) - lam[2], ref[0] + ref[1], atol=4e-6 * scale)


def test_the_spread_test_tells_a_line_from_a_thin_strip():
    # The estimator's spread test asks trace − λ_max > 1e-4 λ_max: on rotated data it must
    # tell 3e-4 from 3e-5, also when the two smaller eigenvalues coincide (collinear points).
    rng = np.random.default_rng(3)
    for eigs, expect in (((0.0, 3e-4, 1.0), True), ((0.0, 3e-5, 1.0), False),
                         ((0.0, 0.0, 1.0), False), ((1e-5, 1e-5, 1.0), False)):  # fmt: skip
        for _ in range(20):
            C = _sym(rng, eigs)
            lam_max = float(_eig(jnp.asarray(C, jnp.float32))[2])
            assert (np.trace(C) - lam_max > 1e-4 * lam_max) == expect, eigs


# ---- thin_svd / lstsq against NumPy's LAPACK (float64) -------------------------------------


@pytest.mark.parametrize("shape", [(121, 3), (120, 6), (126, 6), (6, 6), (3, 3), (2, 3), (40, 1)])
def test_thin_svd_matches_lapack_on_badly_scaled_columns(shape):
    rng = np.random.default_rng(sum(shape))
    A = rng.normal(size=shape)
    A *= np.logspace(2, -3, shape[1])  # column scales 100 … 0.001: σ spread over 5 decades
    A = A.astype(np.float32)
    U, s, Vh = (np.asarray(x, np.float64) for x in jax.jit(thin_svd)(A))
    s_ref = np.linalg.svd(A.astype(np.float64), compute_uv=False)
    k = min(shape)
    assert np.all(np.diff(s) <= 0)  # descending
    # every singular value to a few float32 ε of itself (high relative accuracy), not only of σ_max
    np.testing.assert_allclose(s[:k], s_ref, rtol=2e-6, atol=1e-6 * s_ref[0] * 1e-3)
    assert np.all(s[k:] == 0.0)
    np.testing.assert_allclose((U * s) @ Vh, A, atol=5e-6 * s_ref[0])
    np.testing.assert_allclose(Vh @ Vh.T, np.eye(shape[1]), atol=2e-6)
    np.testing.assert_allclose((U[:, :k]).T @ U[:, :k], np.eye(k), atol=2e-6)


def test_thin_svd_of_rank_deficient_and_zero_matrices():
    A = np.zeros((30, 3), np.float32)
    U, s, Vh = jax.jit(thin_svd)(A)
    assert np.all(np.asarray(s) == 0) and np.all(np.isfinite(U)) and np.all(np.isfinite(Vh))
    rng = np.random.default_rng(3)
    B = rng.normal(size=(50, 4)).astype(np.float32)
    B[:, 3] = B[:, 0] - 2 * B[:, 1]  # rank 3
    s = np.asarray(jax.jit(thin_svd)(B)[1])
    assert s[3] < 1e-6 * s[0] and s[2] > 0.1
    bad = B.copy()
    bad[4, 2] = np.nan
    assert not np.all(np.isfinite(np.asarray(jax.jit(thin_svd)(bad)[1])))


def test_lstsq_matches_numpy_min_norm_solution():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(80, 5)).astype(np.float32)
    Y = rng.normal(size=(80, 3)).astype(np.float32)
    ref = np.linalg.lstsq(A.astype(np.float64), Y.astype(np.float64), rcond=None)[0]
    np.testing.assert_allclose(np.asarray(jax.jit(lstsq)(A, Y)), ref, atol=2e-6)
    A[:, 4] = A[:, 0]  # rank deficient: the minimum-norm solution, as LAPACK's gelsd
    ref = np.linalg.lstsq(A.astype(np.float64), Y.astype(np.float64), rcond=None)[0]
    np.testing.assert_allclose(np.asarray(jax.jit(lstsq)(A, Y)), ref, atol=2e-5)
