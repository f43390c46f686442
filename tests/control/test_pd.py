"""Decoupled PD controller on a pure-JAX kinematic plant q_{k+1} = q_k + dt (M u_k + noise)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.control import PDController, make_pd_controller, pd_init, pd_restart, pd_step
from kpservo.identify import embed_input_map, fit_input_map_masked

DT = 0.1
PATTERNS = np.array(  # (d_t, d_r) of worlds in the batch
    [[2, 1], [1, 0], [0, 1], [3, 0], [3, 3], [2, 0]]
)


def mask_of(d_t, d_r):
    idx = jnp.arange(3)
    return jnp.concatenate([idx < d_t, idx < d_r])


def random_world(key, d_t, d_r):
    """A random, well-conditioned true input map in the masked layout and the world's mask."""
    mask = mask_of(d_t, d_r)
    k1, k2 = jax.random.split(key)
    scale = jnp.concatenate([jnp.full(3, 0.1), jnp.full(3, 0.5)])  # m/s, rad/s per unit input
    A = jax.random.normal(k1, (6, 6)) * 0.3 + jnp.eye(6)
    A = A * scale[:, None] * jax.random.uniform(k2, (1, 6), minval=0.5, maxval=2.0)
    act = mask[:, None] & mask[None, :]
    return jnp.where(act, A, jnp.eye(6)), mask


def rollout(params: PDController, M_true, q0, q_goal, key, steps, noise_t, noise_r):
    """Closed loop on the kinematic plant; returns final q, final state, per-step errors."""
    noise = jnp.concatenate([jnp.full(3, noise_t), jnp.full(3, noise_r)])

    def step(carry, k):
        q, st = carry
        u, st, info = pd_step(params, st, q, q_goal)
        w = jax.random.normal(k, (6,)) * noise
        q = q + DT * (M_true @ u) + jnp.where(params.mask, w, 0.0)
        return (q, st), (info.error_t, info.error_r, info.done, u)

    keys = jax.random.split(key, steps)
    (q, st), trace = jax.lax.scan(step, (q0, pd_init(params)), keys)
    return q, st, trace


def test_closed_loop_converges_from_1000_random_starts_with_identified_M():
    """1000 worlds of mixed dimensions: identify M from a noisy excitation, then servo."""
    B = 1000
    key = jax.random.PRNGKey(0)
    kw, kx, ks, kg, kr = jax.random.split(key, 5)
    worlds = [
        random_world(k, int(a), int(b))
        for k, (a, b) in zip(jax.random.split(kw, len(PATTERNS)), PATTERNS)
    ]
    M_true = jnp.stack([worlds[i % len(PATTERNS)][0] for i in range(B)])
    mask = jnp.stack([worlds[i % len(PATTERNS)][1] for i in range(B)])

    # identification: 80 random steps per world, 1 mm / 0.1° measurement noise
    T = 80
    u_ex = jax.random.normal(kx, (B, T, 6))
    q_ex = jnp.concatenate(
        [jnp.zeros((B, 1, 6)), jnp.cumsum(DT * jnp.einsum("bij,btj->bti", M_true, u_ex), 1)], 1
    )
    meas = jnp.concatenate([jnp.full(3, 1e-3), jnp.full(3, np.deg2rad(0.1))])
    q_ex = q_ex + jax.random.normal(ks, q_ex.shape) * meas
    fit = jax.jit(jax.vmap(lambda q, u, m: fit_input_map_masked(q, u, m, DT)))(q_ex, u_ex, mask)
    assert bool(jnp.all(fit.ok))

    params = jax.vmap(lambda M, m: make_pd_controller(M, DT, mask=m))(fit.M, mask)
    span = jnp.concatenate([jnp.full(3, 0.3), jnp.full(3, 0.8)])  # ±30 cm, ±46°
    q0 = jnp.where(mask, jax.random.uniform(kg, (B, 6), minval=-1, maxval=1) * span, 0.0)
    qg = jnp.where(mask, jax.random.uniform(kr, (B, 6), minval=-1, maxval=1) * span, 0.0)
    run = jax.jit(jax.vmap(lambda p, M, a, b, k: rollout(p, M, a, b, k, 200, 3e-4, 3e-4)))
    q, st, (err_t, err_r, done, u) = run(params, M_true, q0, qg, jax.random.split(key, B))
    success = np.asarray(st.done)
    assert success.mean() == 1.0, f"success rate {success.mean():.3f}"
    # at the step convergence is declared the error is inside both tolerances, and from
    # then on the controller stops commanding (the plant noise may drift it afterwards)
    first = np.argmax(np.asarray(done), axis=1)
    rows = np.arange(B)
    np.testing.assert_array_less(np.asarray(err_t)[rows, first], 5e-3)
    np.testing.assert_array_less(np.asarray(err_r)[rows, first], np.deg2rad(1.0))
    after = np.arange(200)[None, :] >= first[:, None]
    assert np.all(np.asarray(u)[after] == 0.0)
    assert np.median(first) < 80  # ≈ 15 % error reduction per step
    # inactive slots never commanded
    assert np.all(np.asarray(u)[~np.asarray(mask)[:, None, :].repeat(200, 1)] == 0.0)


@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_matches_discrete_closed_loop_recursion(alpha):
    """Exact plant: Δq = kp e + kd ė with ė low-pass filtered — check against NumPy."""
    M, mask = random_world(jax.random.PRNGKey(3), 2, 1)
    p = make_pd_controller(M, DT, mask=mask, derivative_alpha=alpha, tol_t=0.0, tol_r=0.0)
    q0 = jnp.array([0.2, -0.1, 0.0, 0.5, 0.0, 0.0])
    _, _, (err_t, err_r, _, _) = rollout(p, M, q0, jnp.zeros(6), jax.random.PRNGKey(0), 40, 0, 0)
    # reference: per-coordinate recursion in float64
    prev_q = None
    D = np.zeros(3)
    q = np.array(q0)[[0, 1, 3]].astype(float)
    ref_t, ref_r = [], []
    for _ in range(40):
        e = -q
        ref_t.append(np.linalg.norm(e[:2]))
        ref_r.append(abs(e[2]))
        de = np.zeros(3) if prev_q is None else -(q - prev_q)
        D = np.zeros(3) if prev_q is None else alpha * D + (1 - alpha) * de
        prev_q = q.copy()
        q = q + 0.2 * e + 0.3 * D
    np.testing.assert_allclose(err_t, ref_t, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(err_r, ref_r, rtol=1e-4, atol=1e-7)
    # geometric convergence at the dominant pole (≈ 0.855 per step)
    assert ref_t[-1] < 0.87**39 * ref_t[0] * 3


def test_paper_gains_converge_and_larger_kp_is_unstable():
    M, mask = random_world(jax.random.PRNGKey(4), 1, 0)
    q0 = jnp.array([0.3, 0, 0, 0, 0, 0.0])
    ok = make_pd_controller(M, DT, mask=mask, run_forever=True)
    _, _, (e_ok, _, _, _) = rollout(ok, M, q0, jnp.zeros(6), jax.random.PRNGKey(0), 100, 0, 0)
    assert float(e_ok[-1]) < 1e-6
    bad = make_pd_controller(M, DT, mask=mask, kp=2.5, kd=0.0, run_forever=True)
    _, _, (e_bad, _, _, _) = rollout(bad, M, q0, jnp.zeros(6), jax.random.PRNGKey(0), 30, 0, 0)
    assert float(e_bad[-1]) > float(e_bad[0])  # |1 − kp| > 1: the test can fail


def test_saturation_clip_and_scale():
    M, mask = random_world(jax.random.PRNGKey(5), 3, 3)
    q, qg = jnp.zeros(6), jnp.array([1.0, -0.5, 0.2, 0.9, -0.3, 0.1])
    free = make_pd_controller(M, DT, mask=mask)
    u_free, _, info_free = pd_step(free, pd_init(free), q, qg)
    assert not bool(info_free.saturated)
    lim = 0.5 * float(jnp.max(jnp.abs(u_free)))
    clip = make_pd_controller(M, DT, mask=mask, u_max=lim)
    u_clip, _, info = pd_step(clip, pd_init(clip), q, qg)
    assert bool(info.saturated)
    assert float(jnp.max(jnp.abs(u_clip))) <= lim + 1e-6
    np.testing.assert_allclose(u_clip, jnp.clip(u_free, -lim, lim), rtol=1e-6)
    scale = make_pd_controller(M, DT, mask=mask, u_max=lim, saturation="scale")
    u_sc, _, _ = pd_step(scale, pd_init(scale), q, qg)
    assert float(jnp.max(jnp.abs(u_sc))) == pytest.approx(lim, rel=1e-5)
    np.testing.assert_allclose(
        u_sc / jnp.linalg.norm(u_sc), u_free / jnp.linalg.norm(u_free), atol=1e-6
    )
    # saturated loop still converges (slower)
    _, st, _ = rollout(clip, M, q, qg, jax.random.PRNGKey(1), 300, 0, 0)
    assert bool(st.done)


def test_convergence_is_held_for_n_steps_and_latched():
    M, mask = random_world(jax.random.PRNGKey(6), 2, 1)
    p = make_pd_controller(M, DT, mask=mask, hold_steps=7)
    q0 = jnp.array([0.2, 0.1, 0, -0.4, 0, 0])
    _, st, (err_t, err_r, done, u) = rollout(
        p, M, q0, jnp.zeros(6), jax.random.PRNGKey(0), 80, 0, 0
    )
    within = (np.asarray(err_t) <= 5e-3) & (np.asarray(err_r) <= np.deg2rad(1.0))
    first_in = int(np.argmax(within))
    first_done = int(np.argmax(np.asarray(done)))
    assert np.all(within[first_in : first_done + 1])
    assert first_done == first_in + 6  # the 7th consecutive step inside the tolerances
    assert np.all(np.asarray(done)[first_done:]) and not np.any(np.asarray(done)[:first_done])
    assert np.all(np.asarray(u)[first_done:] == 0.0)
    # noise larger than the tolerance: never done
    _, st_noisy, _ = rollout(p, M, q0, jnp.zeros(6), jax.random.PRNGKey(0), 80, 0.05, 0.0)
    assert not bool(st_noisy.done)


def test_stabilisation_mode_runs_forever_and_rejects_a_disturbance():
    M, mask = random_world(jax.random.PRNGKey(7), 2, 1)
    p = make_pd_controller(M, DT, mask=mask, run_forever=True)
    q, st = jnp.array([0.1, 0.0, 0, 0.3, 0, 0]), pd_init(p)
    errs, dones = [], []
    for k in range(120):
        u, st, info = pd_step(p, st, q, jnp.zeros(6))
        q = q + DT * (M @ u)
        if k == 60:
            q = q + jnp.array([0.15, -0.1, 0, 0.4, 0, 0])  # kick
        errs.append(float(info.error_t))
        dones.append(bool(info.done))
    assert not any(dones)
    assert errs[62] > 0.1 and errs[-1] < 1e-4


def test_restart_forgets_the_derivative_and_the_hold_count():
    """After pd_restart the next step is the proportional term alone (as the very first step
    of a fresh controller), whatever q did while the loop was held."""
    M, mask = random_world(jax.random.PRNGKey(3), 2, 1)
    p = make_pd_controller(M, DT, mask=mask, kp=0.2, kd=0.3, hold_steps=3)
    goal = jnp.zeros(6)
    st = pd_init(p)
    for q in (jnp.array([0.2, 0.1, 0, -0.4, 0, 0]), jnp.array([0.15, 0.08, 0, -0.3, 0, 0])):
        _, st, _ = pd_step(p, st, q, goal)
    q_after = jnp.array([0.05, -0.02, 0, 0.1, 0, 0])  # far from where the history left it
    u_restart, st2, info = pd_step(p, pd_restart(st), q_after, goal)
    u_fresh, _, _ = pd_step(p, pd_init(p), q_after, goal)
    np.testing.assert_allclose(u_restart, u_fresh, rtol=1e-6, atol=1e-9)
    assert int(pd_restart(st).count) == 0 and int(st2.steps) == int(st.steps) + 1


def test_inactive_slots_are_ignored_and_concrete_M_equals_masked():
    M, mask = random_world(jax.random.PRNGKey(8), 2, 1)
    slots = [0, 1, 3]
    M_d = M[np.ix_(slots, slots)]
    p6 = make_pd_controller(M, DT, mask=mask)
    pd = make_pd_controller(M_d, DT, d_t=2)
    np.testing.assert_array_equal(pd.mask, mask)
    np.testing.assert_allclose(pd.M_inv, p6.M_inv, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(embed_input_map(M_d, 2, 1), M, atol=0)
    q = jnp.array([0.1, 0.2, 55.0, -0.3, 9.0, -9.0])  # garbage in inactive slots
    qg = jnp.array([0.0, 0.0, -7.0, 0.0, 1.0, 2.0])
    u, _, info = pd_step(p6, pd_init(p6), q, qg)
    assert np.all(np.asarray(u)[[2, 4, 5]] == 0.0)
    np.testing.assert_array_equal(np.asarray(info.error)[[2, 4, 5]], 0.0)
    u_clean, _, _ = pd_step(p6, pd_init(p6), jnp.where(mask, q, 0.0), jnp.where(mask, qg, 0.0))
    np.testing.assert_allclose(u, u_clean)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="d_t"):
        make_pd_controller(jnp.eye(3), DT)
    with pytest.raises(ValueError, match="derivative_alpha"):
        make_pd_controller(jnp.eye(6), DT, derivative_alpha=1.0)
    with pytest.raises(ValueError, match="saturation"):
        make_pd_controller(jnp.eye(6), DT, saturation="soft")
    with pytest.raises(ValueError, match="kp"):
        make_pd_controller(jnp.eye(6), DT, kp=jnp.ones(3))
