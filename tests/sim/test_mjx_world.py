"""MJX batch world: agrees with MuJoCo on the CPU, batches over planes, fixed tree shape."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.geometry.se3 import Pose
from kpservo.sim import tshape
from kpservo.sim.explore import ExploreConfig, explore, explore_jax
from kpservo.sim.mjx_world import METRIC_KEYS, MJXWorld


@pytest.fixture(scope="module")
def world() -> MJXWorld:
    return MJXWorld(tshape.TShapeConfig(seed=3))


def test_mjx_and_cpu_trajectories_agree(world):
    cpu = tshape.TShapeWorld(world.config)
    q0 = np.array([0.02, -0.03, 0.4])
    cpu.reset(qpos=q0)
    T_cam_W = Pose(jnp.asarray(cpu.T_cam_W.R, jnp.float32), jnp.asarray(cpu.T_cam_W.t, jnp.float32))
    u = explore(11, cpu.joint_range, q0=q0, cfg=ExploreConfig(steps=40))
    with jax.debug_key_reuse(True):
        state = world.reset_jit(jax.random.key(0), jnp.asarray(q0, jnp.float32), T_cam_W)
    for k in range(len(u)):
        state = world.step_jit(state, jnp.asarray(u[k], jnp.float32))
        cpu.apply(u[k])
        if k % 10 == 9:
            np.testing.assert_allclose(np.asarray(state.data.qpos), cpu.qpos, atol=2e-5)
            P, T = world.body_pose_cam(state), cpu.body_pose_cam()
            np.testing.assert_allclose(np.asarray(P.R), T.R, atol=2e-5)
            np.testing.assert_allclose(np.asarray(P.t), T.t, atol=2e-5)
    # Forward kinematics from q agrees with MJX's xpos/xmat.
    Pq = world.pose_from_q(state.T_cam_W, state.data.qpos)
    np.testing.assert_allclose(
        np.asarray(Pq.t), np.asarray(world.body_pose_cam(state).t), atol=1e-5
    )
    assert int(state.step) == len(u)


def test_batch_rollout_worlds_differ_and_stay_in_view(world):
    B, T = 6, 120
    keys = jax.random.split(jax.random.key(1), B)
    explore_keys = jax.random.split(jax.random.key(2), B)

    @jax.jit
    def rollout(keys):
        states = world.reset_batch(keys)
        us = jax.vmap(lambda k, q: explore_jax(k, world.joint_range, q))(
            explore_keys, states.data.qpos
        )

        def body(s, u):
            s = world.step_batch(s, u)
            return s, (s.metrics["in_view"], s.data.qpos)

        s, (in_view, q) = jax.lax.scan(body, states, jnp.swapaxes(us, 0, 1))
        return states, s, in_view, q

    s0, s, in_view, q = rollout(keys)
    assert set(s0.metrics) == set(METRIC_KEYS) == set(s.metrics)
    assert jax.tree.structure(s0) == jax.tree.structure(s)
    assert q.shape == (T, B, 3) and bool(jnp.all(jnp.isfinite(q)))
    assert bool(jnp.all(in_view)) and bool(jnp.all(s0.metrics["in_view"]))
    assert np.all(np.asarray(s.step) == T)
    q0 = np.asarray(s0.data.qpos)  # initial states differ too
    assert len(np.unique(np.round(q0, 5), axis=0)) == B
    # Worlds differ in plane orientation; every tilt within the configured bound.
    n = np.asarray(s.T_cam_W.R)[:, :, 2]  # plane normal in each camera frame
    tilt = np.degrees(np.arccos(np.clip(-n[:, 2], -1, 1)))
    assert np.all(tilt <= world.config.max_tilt_deg + 1e-3)
    assert np.ptp(tilt) > 1.0 and len(np.unique(np.round(n, 4), axis=0)) == B
    # The camera looks at the plane centre from camera_distance_m.
    t = np.asarray(s.T_cam_W.t)
    np.testing.assert_allclose(t[:, :2], 0, atol=1e-5)
    np.testing.assert_allclose(t[:, 2], world.config.camera_distance_m, atol=1e-5)


def test_batch_world_rejects_planes_out_of_view():
    with pytest.raises(ValueError, match="out of view"):
        MJXWorld(tshape.TShapeConfig(slide_range_m=0.2))
    with pytest.raises(ValueError, match="out of view"):
        MJXWorld(tshape.TShapeConfig(slide_range_m=0.2, yaw_deg=0.0))
    with pytest.raises(ValueError, match="background"):
        MJXWorld(tshape.TShapeConfig(max_tilt_deg=45.0, slide_range_m=0.05))
    assert math.isclose(MJXWorld().config.max_tilt_deg, 30.0)


def test_chain_physics_is_taken_and_matches_mjx_step_in_and_beyond_the_limits(world):
    """physics="chain" (the default here) against mjx.step, substep by substep, from states
    inside the range, on it and past it (limit rows active), kinematic and lagging velocities,
    commands pushing into the limits and away from them."""
    from mujoco import mjx

    from kpservo.sim.mjx_world import _chain_constants, chain_substep

    assert world.physics == "chain"
    chain, why = _chain_constants(world.mj_model)
    assert chain is not None, why
    rng = np.random.default_rng(7)
    lo, hi = world.joint_range[:, 0], world.joint_range[:, 1]
    n = 64
    span = hi - lo
    q = rng.uniform(lo - 0.02 * span, hi + 0.02 * span, (n, 3))
    q[: n // 4] = np.where(rng.random((n // 4, 3)) < 0.5, lo, hi)  # exactly on a limit
    q[n // 4 : n // 2] = np.where(rng.random((n // 4, 3)) < 0.5, lo - 1e-4, hi + 1e-4)  # width
    v = rng.normal(0, 1, (n, 3)) * np.array([0.3, 0.3, 3.0])
    u = np.where(rng.random((n, 3)) < 0.5, v, rng.normal(0, 1, (n, 3)) * [0.3, 0.3, 3.0])
    q, v, u = (jnp.asarray(x, jnp.float32) for x in (q, v, u))
    data0 = mjx.make_data(world.model)

    @jax.jit
    @jax.vmap
    def ref(q, v, u):
        d = data0.replace(qpos=q, qvel=v, ctrl=u)
        out = []
        for _ in range(5):
            d = mjx.step(world.model, d)
            out.append((d.qpos, d.qvel))
        return out

    @jax.jit
    @jax.vmap
    def fast(q, v, u):
        out = []
        for _ in range(5):
            q, v = chain_substep(chain, q, v, u)
            out.append((q, v))
        return out

    for (q_r, v_r), (q_f, v_f) in zip(ref(q, v, u), fast(q, v, u), strict=True):
        np.testing.assert_allclose(np.asarray(q_f), np.asarray(q_r), rtol=0, atol=2e-6)
        np.testing.assert_allclose(np.asarray(v_f), np.asarray(v_r), rtol=1e-4, atol=2e-5)


def test_chain_and_mjx_worlds_step_alike():
    """A whole control step (reset, substeps, kinematics, metrics) of both physics paths."""
    cfg = tshape.TShapeConfig(seed=3)
    fast, ref = MJXWorld(cfg, physics="chain"), MJXWorld(cfg, physics="mjx")
    assert ref.physics == "mjx"
    keys = jax.random.split(jax.random.key(4), 16)
    s_f, s_r = fast.reset_batch(keys), ref.reset_batch(keys)
    u = jax.random.normal(jax.random.key(5), (16, 3)) * jnp.array([0.3, 0.3, 3.0])
    for _ in range(4):
        s_f, s_r = fast.step_batch(s_f, u), ref.step_batch(s_r, u)
    for a, b in ((s_f.data.qpos, s_r.data.qpos), (s_f.data.xmat, s_r.data.xmat),
                 (s_f.data.xpos, s_r.data.xpos), (s_f.data.time, s_r.data.time)):  # fmt: skip
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-5)
    np.testing.assert_array_equal(s_f.metrics["in_view"], s_r.metrics["in_view"])
    with pytest.raises(ValueError, match="physics"):
        MJXWorld(cfg, physics="fast")
