"""Exploration policy: seeded, smooth, exciting, and it keeps the body in view."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.sim import tshape
from kpservo.sim.explore import (
    ExploreConfig,
    commands_jax,
    commands_np,
    explore,
    explore_jax,
    integrate,
    sample_params_np,
)


def _corners_in_view(cfg: tshape.TShapeConfig, q_traj: np.ndarray) -> np.ndarray:
    """(T+1,) bool: all 8 top-face corners project inside the image (NumPy kinematics)."""
    tilt, az, yaw = cfg.plane_angles_rad()
    T_W_cam = tshape.camera_pose_in_plane(tilt, az, yaw, cfg.camera_distance_m)
    R_wc, c = np.asarray(T_W_cam.R), np.asarray(T_W_cam.t)
    intr = cfg.intrinsics()
    corners = tshape.top_face_corners(cfg)
    ok = []
    for q in q_traj:
        P = tshape.body_pose_plane(q, cfg)
        pw = corners @ np.asarray(P.R).T + np.asarray(P.t)
        pc = (pw - c) @ R_wc
        uv = tshape.project_np(pc, intr)
        ok.append(
            np.all(pc[:, 2] > 0) and np.all((uv >= 0) & (uv <= [intr.width - 1, intr.height - 1]))
        )
    return np.array(ok)


def test_exploration_keeps_body_in_view_over_50_seeds():
    ecfg = ExploreConfig()
    assert ecfg.steps == 120
    covered = []
    for seed in range(50):
        cfg = tshape.TShapeConfig(seed=seed)  # a different random plane per seed
        jr = np.array(
            [[-cfg.slide_range_m, cfg.slide_range_m]] * 2
            + [[-np.radians(cfg.hinge_range_deg), np.radians(cfg.hinge_range_deg)]]
        )
        u = explore(seed, jr, cfg=ecfg)
        assert u.shape == (120, 3)
        q = integrate(np.zeros(3), u, ecfg.dt_s)
        assert np.all(q >= jr[:, 0]) and np.all(q <= jr[:, 1])
        assert _corners_in_view(cfg, q).all(), seed
        assert np.all(np.abs(u) <= np.array(ecfg.max_speed) + 1e-12)
        covered.append(np.ptp(q, axis=0) / np.ptp(jr, axis=1))
    covered = np.array(covered)
    # It excites every joint: the median run sweeps a good part of each range.
    assert np.all(np.median(covered, axis=0) > 0.15), np.median(covered, axis=0)


def test_exploration_in_mujoco_stays_in_view():
    cfg = tshape.TShapeConfig(seed=3, tilt_deg=30.0)
    w = tshape.TShapeWorld(cfg)
    u = explore(7, w.joint_range)
    qs = [w.qpos]
    for uk in u:
        w.apply(uk)
        qs.append(w.qpos)
    np.testing.assert_allclose(np.array(qs), integrate(np.zeros(3), u, cfg.dt_s), atol=1e-9)
    assert _corners_in_view(cfg, np.array(qs)).all()


def test_smooth_and_seeded():
    jr = np.array([[-0.1, 0.1], [-0.1, 0.1], [-2.6, 2.6]])
    u1, u2, u3 = explore(1, jr), explore(1, jr), explore(2, jr)
    np.testing.assert_array_equal(u1, u2)
    assert not np.allclose(u1, u3)
    cfg = ExploreConfig()
    # Smooth: per-step change is a small fraction of the speed bound.
    du = np.abs(np.diff(u1, axis=0)) / np.array(cfg.max_speed)
    assert du.max() < 0.35, du.max()
    assert np.median(du) < 0.1


def test_jax_matches_numpy_on_the_same_parameters():
    cfg = ExploreConfig()
    jr = np.array([[-0.1, 0.1], [-0.1, 0.1], [-2.6, 2.6]])
    q0 = np.array([0.05, -0.08, 1.0])  # start near the limits: pull-back and clipping act
    params = sample_params_np(np.random.default_rng(0), cfg)
    u_np = commands_np(params, jr, q0, cfg)
    p32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    u_jx = jax.jit(commands_jax, static_argnums=3)(
        p32, jnp.asarray(jr, jnp.float32), jnp.asarray(q0, jnp.float32), cfg
    )
    np.testing.assert_allclose(np.asarray(u_jx), u_np, atol=2e-5)
    # vmapped over keys, shapes and bounds hold.
    keys = jax.random.split(jax.random.key(0), 16)
    ub = jax.jit(jax.vmap(lambda k: explore_jax(k, jr)))(keys)
    assert ub.shape == (16, 120, 3)
    qb = jnp.cumsum(ub * cfg.dt_s, axis=1)
    assert bool(jnp.all(jnp.abs(qb) <= jnp.asarray(jr[:, 1]) + 1e-5))
