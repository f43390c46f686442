"""Input-map fitting and the analytic map of eq. (1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.geometry import Pose
from kpservo.identify import (
    analytic_input_map,
    discover_config_space,
    embed_input_map,
    fit_input_map,
    fit_input_map_masked,
    fit_input_map_report,
)
from kpservo.identify.synthetic import gantry, planar, random_rotation


def f32(x):
    return jnp.asarray(x, jnp.float32)


def rel_err(A, B):
    return float(np.linalg.norm(np.asarray(A) - np.asarray(B)) / np.linalg.norm(np.asarray(B)))


def integrate(M, u, dt, q0=None, noise=0.0, rng=None):
    """Config-level plant q_{k+1} = q_k + dt M u_k (+ measurement noise), float64."""
    T = u.shape[0]
    q = np.zeros((T + 1, M.shape[0])) if q0 is None else np.tile(q0, (T + 1, 1))
    q[1:] = q[0] + np.cumsum(dt * u @ M.T, axis=0)
    if noise:
        q = q + rng.normal(scale=noise, size=q.shape)
    return q


# ---- least squares -------------------------------------------------------------------


@pytest.mark.parametrize("d", [1, 3, 6])
def test_recovers_M_from_config_level_data(d):
    rng = np.random.default_rng(d)
    M = rng.normal(size=(d, d)) * 0.2 + np.eye(d) * 0.5
    u = rng.normal(size=(60, d))
    q = integrate(M, u, 0.1)
    fit = fit_input_map_report(f32(q), f32(u), 0.1)
    assert bool(fit.ok) and int(fit.rank) == d
    assert rel_err(fit.M, M) < 1e-4
    assert float(fit.relative_residual) < 1e-4
    np.testing.assert_allclose(fit_input_map(f32(q), f32(u), 0.1), fit.M)


def test_rectangular_and_float64_reference():
    rng = np.random.default_rng(1)
    M = rng.normal(size=(2, 3))
    u = rng.normal(size=(40, 3))
    q = integrate(M, u, 0.05, noise=1e-3, rng=rng)
    fit = fit_input_map_report(f32(q), f32(u), 0.05)
    # NumPy float64 least squares on the same equations
    Y = (q[1:] - q[:-1]) / 0.05
    ref = np.linalg.lstsq(u, Y, rcond=None)[0].T
    np.testing.assert_allclose(fit.M, ref, rtol=2e-3, atol=2e-3)
    resid = Y - u @ ref.T
    np.testing.assert_allclose(fit.residual_rms, np.sqrt(np.mean(resid**2)), rtol=1e-2)


def planar_frames(seq, n):
    """The input frame F of a planar mechanism and its input directions (lifts) in F."""
    # F: z along the plane normal, x along the first actuator's direction projected in-plane
    x = seq.A_t[:, 0] - np.dot(seq.A_t[:, 0], n) * n
    x /= np.linalg.norm(x)
    R_QF = np.stack([x, np.cross(n, x), n], axis=1)
    lift_t = R_QF.T @ seq.A_t  # (3, 2), in F
    lift_r = R_QF.T @ seq.A_r  # (3, 1) = [0, 0, w]
    return R_QF, lift_t, lift_r


@pytest.mark.parametrize("seed", range(3))
def test_M_recovered_within_2_percent_on_noise_free_planar_poses(seed):
    """Identification end to end from poses: discover → q = f(R, t) → fit, vs eq. (1)."""
    rng = np.random.default_rng(100 + seed)
    seq, n = planar(rng)
    cs = discover_config_space(
        f32(seq.R), f32(seq.t), ref_centroid=f32(seq.centroid), inputs=f32(seq.u)
    )
    assert (cs.d_t, cs.d_r) == (2, 1)
    q = cs.trim(cs.to_configs(f32(seq.R), f32(seq.t)))
    fit = fit_input_map_report(q, f32(seq.u), seq.dt)
    U_t, U_r = cs.concrete()
    R_QF, lift_t, lift_r = planar_frames(seq, n)
    # the pivot moves with the translation stage and the body turns about it: t_QF = 0
    M_true = analytic_input_map(
        U_t, U_r, f32(R_QF), jnp.zeros(3), lift_t=f32(lift_t), lift_r=f32(lift_r)
    )
    assert bool(fit.ok)
    assert rel_err(fit.M, M_true) <= 0.02
    # without the commands the pivot is only located to ~2 cm: still a few % at most
    cs2 = discover_config_space(f32(seq.R), f32(seq.t), ref_centroid=f32(seq.centroid))
    fit2 = fit_input_map_report(cs2.trim(cs2.to_configs(f32(seq.R), f32(seq.t))), f32(seq.u), 0.1)
    U_t2, U_r2 = cs2.concrete()
    M_true2 = analytic_input_map(
        U_t2, U_r2, f32(R_QF), jnp.zeros(3), lift_t=f32(lift_t), lift_r=f32(lift_r)
    )
    assert rel_err(fit2.M, M_true2) <= 0.06


def test_M_recovered_on_gantry():
    rng = np.random.default_rng(110)
    seq = gantry(rng)
    cs = discover_config_space(f32(seq.R), f32(seq.t))
    assert (cs.d_t, cs.d_r) == (3, 0)
    fit = fit_input_map_report(cs.trim(cs.to_configs(f32(seq.R), f32(seq.t))), f32(seq.u), 0.1)
    U_t, _ = cs.concrete()
    M_true = analytic_input_map(
        U_t,
        jnp.zeros((3, 0)),
        jnp.eye(3),
        jnp.zeros(3),
        lift_t=f32(seq.A_t),
        lift_r=jnp.zeros((3, 0)),
    )
    assert rel_err(fit.M, M_true) <= 0.02


def test_raw_ku_coupling_is_the_eq1_translation_term_at_small_angles():
    """Raw KU translations: q̇_t picks up [c]× ω, eq. (1)'s B [t]× R A⁺ block with t = pivot."""
    rng = np.random.default_rng(120)
    seq, n = planar(rng, w=0.08)  # ≈ 1° RMS: the linearisation at the reference holds
    cs = discover_config_space(f32(seq.R), f32(seq.t), translation_origin="raw")
    assert (cs.d_t, cs.d_r) == (2, 1)
    fit = fit_input_map_report(cs.trim(cs.to_configs(f32(seq.R), f32(seq.t))), f32(seq.u), 0.1)
    U_t, U_r = cs.concrete()
    R_QF, lift_t, lift_r = planar_frames(seq, n)
    M_eq1 = analytic_input_map(
        U_t, U_r, f32(R_QF), f32(seq.c0), lift_t=f32(lift_t), lift_r=f32(lift_r)
    )
    M_decoupled = analytic_input_map(
        U_t, U_r, f32(R_QF), jnp.zeros(3), lift_t=f32(lift_t), lift_r=f32(lift_r)
    )
    assert rel_err(fit.M, M_eq1) < 0.03
    assert rel_err(fit.M, M_decoupled) > 0.1  # the coupling is real, and eq. (1) explains it


# ---- analytic map --------------------------------------------------------------------


def test_analytic_map_matches_projected_adjoint():
    """Eq. (1) equals P_Q Ad_{T_QF} P_F⁺ with Pose.adjoint (independent construction)."""
    rng = np.random.default_rng(130)
    R = f32(random_rotation(rng))
    t = f32(rng.normal(size=3))
    axes = random_rotation(rng)
    U_t, U_r = f32(axes[:, :2]), f32(random_rotation(rng)[:, :1])
    M = analytic_input_map(U_t, U_r, R, t)
    Ad = np.asarray(Pose(R, t).adjoint())  # twists [ω; ν]
    # u = [ν'; ω'] -> lifted twist [ω; ν] = [U_r ω'; U_t ν']
    lift = np.zeros((6, 3))
    lift[:3, 2:] = np.asarray(U_r)
    lift[3:, :2] = np.asarray(U_t)
    proj = np.zeros((3, 6))  # [q̇_t; q̇_r] = [U_tᵀ ν; U_rᵀ ω]
    proj[:2, 3:] = np.asarray(U_t).T
    proj[2:, :3] = np.asarray(U_r).T
    np.testing.assert_allclose(M, proj @ Ad @ lift, atol=1e-5)
    # identity frames and full 6-DoF axes: M = identity
    M6 = analytic_input_map(jnp.eye(3), jnp.eye(3), jnp.eye(3), jnp.zeros(3))
    np.testing.assert_allclose(M6, np.eye(6), atol=1e-7)


# ---- robustness, smoothing -----------------------------------------------------------


def test_huber_irls_resists_outliers():
    rng = np.random.default_rng(140)
    M = np.array([[0.1, 0.02, 0.0], [-0.03, 0.08, 0.01], [0.0, 0.0, 0.5]])
    u = rng.normal(size=(150, 3))
    Y = u @ M.T + rng.normal(scale=1e-3, size=(150, 3))
    bad = rng.choice(150, size=15, replace=False)
    Y[bad] += rng.normal(scale=0.5, size=(15, 3))  # tracking glitches
    q = np.concatenate([np.zeros((1, 3)), np.cumsum(0.1 * Y, axis=0)])
    plain = fit_input_map_report(f32(q), f32(u), 0.1)
    robust = fit_input_map_report(f32(q), f32(u), 0.1, robust=True)
    assert rel_err(robust.M, M) < 0.02
    assert rel_err(plain.M, M) > 3 * rel_err(robust.M, M)


def test_smoothing_exact_on_clean_data_and_helps_with_noise():
    rng = np.random.default_rng(150)
    M = np.array([[0.1, 0.03], [0.0, 0.4]])
    u = rng.normal(size=(200, 2))
    q_clean = integrate(M, u, 0.1)
    sm = fit_input_map_report(f32(q_clean), f32(u), 0.1, smoothing=5)
    assert rel_err(sm.M, M) < 1e-4 and int(sm.num_samples) == 196
    q = q_clean + rng.normal(scale=4e-3, size=q_clean.shape)
    e_plain = rel_err(fit_input_map_report(f32(q), f32(u), 0.1).M, M)
    e_smooth = rel_err(fit_input_map_report(f32(q), f32(u), 0.1, smoothing=5).M, M)
    assert e_smooth < 0.5 * e_plain


def test_valid_mask_drops_steps():
    rng = np.random.default_rng(160)
    M = np.array([[0.2, 0.0], [0.1, 0.3]])
    u = rng.normal(size=(50, 2))
    q = integrate(M, u, 0.1)
    q[20] += 3.0  # a lost frame: both steps touching it are invalid
    valid = np.ones(50, bool)
    valid[[19, 20]] = False
    fit = fit_input_map_report(f32(q), f32(u), 0.1, valid=jnp.asarray(valid))
    assert rel_err(fit.M, M) < 1e-4 and int(fit.num_samples) == 48


# ---- poor excitation -----------------------------------------------------------------


def test_poor_excitation_is_a_clear_error():
    rng = np.random.default_rng(170)
    M = np.eye(3) * 0.3
    u = rng.normal(size=(40, 3))
    u0 = u.copy()
    u0[:, 2] = 0.0  # one input never excited
    with pytest.raises(ValueError, match="rank deficient"):
        fit_input_map(f32(integrate(M, u0, 0.1)), f32(u0), 0.1)
    u1 = u.copy()
    u1[:, 1] = u1[:, 0]  # two inputs always equal
    with pytest.raises(ValueError, match="rank deficient|ill-conditioned"):
        fit_input_map(f32(integrate(M, u1, 0.1)), f32(u1), 0.1)
    u2 = u.copy()
    u2[:, 1] = u2[:, 0] + 1e-3 * rng.normal(size=40)  # nearly equal
    with pytest.raises(ValueError, match="ill-conditioned"):
        fit_input_map(f32(integrate(M, u2, 0.1)), f32(u2), 0.1)
    with pytest.raises(ValueError, match="too short"):
        fit_input_map(f32(integrate(M, u[:4], 0.1)), f32(u[:4]), 0.1)
    report = fit_input_map_report(f32(integrate(M, u0, 0.1)), f32(u0), 0.1)
    assert not bool(report.ok) and int(report.rank) == 2 and np.isinf(float(report.cond))
    assert np.all(np.isfinite(np.asarray(report.M)))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="one more sample"):
        fit_input_map(jnp.zeros((10, 2)), jnp.zeros((10, 2)), 0.1)
    with pytest.raises(ValueError, match="dt"):
        fit_input_map(jnp.zeros((11, 2)), jnp.zeros((10, 2)), 0.0)
    with pytest.raises(ValueError, match="smoothing"):
        fit_input_map(jnp.zeros((11, 2)), jnp.zeros((10, 2)), 0.1, smoothing=20)
    with pytest.raises(ValueError, match="masked fit"):
        fit_input_map_masked(jnp.zeros((11, 3)), jnp.zeros((10, 3)), jnp.ones(3, bool), 0.1)


def test_fit_under_jit_returns_unchecked_M():
    rng = np.random.default_rng(175)
    M = np.eye(2) * 0.3
    u = rng.normal(size=(30, 2))
    q = integrate(M, u, 0.1)
    out = jax.jit(lambda q, u: fit_input_map(q, u, 0.1))(f32(q), f32(u))
    assert rel_err(out, M) < 1e-4


# ---- masked, vmappable form ----------------------------------------------------------


def test_masked_fit_matches_concrete_fit_and_vmaps():
    rng = np.random.default_rng(180)
    worlds = []
    for d_t, d_r in [(2, 1), (1, 0), (3, 3)]:
        d = d_t + d_r
        M = rng.normal(size=(d, d)) * 0.1 + np.eye(d) * 0.4
        u = rng.normal(size=(50, d))
        q = integrate(M, u, 0.1, noise=1e-4, rng=rng)
        worlds.append((d_t, d_r, M, u, q))
    qs, us, masks, singles = [], [], [], []
    for d_t, d_r, _M, u, q in worlds:
        idx = jnp.arange(3)
        mask = jnp.concatenate([idx < d_t, idx < d_r])
        slots = list(range(d_t)) + [3 + i for i in range(d_r)]
        q6 = np.full((q.shape[0], 6), 7.0)  # garbage in inactive slots must not matter
        u6 = np.full((u.shape[0], 6), -3.0)
        q6[:, slots], u6[:, slots] = q, u
        qs.append(f32(q6))
        us.append(f32(u6))
        masks.append(mask)
        singles.append(embed_input_map(fit_input_map(f32(q), f32(u), 0.1), d_t, d_r))
    batched = jax.vmap(lambda q, u, m: fit_input_map_masked(q, u, m, 0.1))(
        jnp.stack(qs), jnp.stack(us), jnp.stack(masks)
    )
    assert batched.M.shape == (3, 6, 6)
    assert np.all(np.asarray(batched.ok))
    for i in range(3):
        np.testing.assert_allclose(batched.M[i], singles[i], atol=2e-4)
        inactive = ~np.asarray(masks[i])
        Mi = np.asarray(batched.M[i])
        np.testing.assert_array_equal(Mi[np.ix_(inactive, inactive)], np.eye(inactive.sum()))
        assert np.all(Mi[np.ix_(inactive, ~inactive)] == 0)
        assert np.all(Mi[np.ix_(~inactive, inactive)] == 0)
