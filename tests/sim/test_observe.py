"""Keypoint-level observation model: its statistics match its parameters."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.geometry.se3 import Pose, compose_np, inverse_np
from kpservo.sim import tshape
from kpservo.sim.observe import (
    ObsState,
    SceneGeometry,
    TrackerProfile,
    intrinsics_array,
    observe,
    sample_top_face,
    scene_depth,
)

CFG = tshape.TShapeConfig(seed=2, tilt_deg=25.0)
INTR = CFG.intrinsics()
INTR_A = intrinsics_array(INTR)  # (6,) array: jit/vmap arguments must be arrays


def _pose(q=(0.03, -0.02, 0.5)) -> Pose:
    tilt, az, yaw = CFG.plane_angles_rad()
    T_cam_W = inverse_np(tshape.camera_pose_in_plane(tilt, az, yaw, CFG.camera_distance_m))
    T = compose_np(T_cam_W, tshape.body_pose_plane(np.asarray(q), CFG))
    return Pose(jnp.asarray(T.R, jnp.float32), jnp.asarray(T.t, jnp.float32))


def _truth(T: Pose, pts: np.ndarray):
    R, t = np.asarray(T.R, float), np.asarray(T.t, float)
    pc = pts @ R.T + t
    return tshape.project_np(pc, INTR), pc


obs = jax.jit(observe)
N = 20000  # one size for every statistics test: one compilation


def _run(profile, n=N, key=0, q=(0.03, -0.02, 0.5)):
    T = _pose(q)
    pts = sample_top_face(jax.random.key(100), n)
    uv, P, valid, st = obs(jax.random.key(key), profile, T, pts, INTR_A, ObsState.init(n))
    uv_t, pc = _truth(T, np.asarray(pts, float))
    return np.asarray(uv), np.asarray(P), np.asarray(valid), st, uv_t, pc


def test_noiseless_profile_reproduces_the_truth():
    p = TrackerProfile(pixel_sigma_px=0.0, depth_sigma_rel=0.0)
    uv, P, valid, st, uv_t, pc = _run(p)
    assert valid.all()
    np.testing.assert_allclose(uv, uv_t, atol=2e-3)
    np.testing.assert_allclose(P, pc, atol=2e-5)


def test_pixel_noise_std_matches():
    p = TrackerProfile(pixel_sigma_px=0.7, depth_sigma_rel=0.0)
    uv, P, valid, st, uv_t, _ = _run(p)
    r = (uv - uv_t)[valid]
    assert abs(r.std(axis=0) - 0.7).max() < 0.02
    assert abs(r.mean(axis=0)).max() < 0.02


def test_depth_noise_relative_std_matches():
    p = TrackerProfile(pixel_sigma_px=0.0, depth_sigma_rel=0.02)
    uv, P, valid, st, uv_t, pc = _run(p)
    rel = P[valid, 2] / pc[valid, 2] - 1
    assert abs(rel.std() - 0.02) < 0.0008 and abs(rel.mean()) < 0.0008


def test_outlier_rate_and_jumps():
    p = TrackerProfile(pixel_sigma_px=0.5, outlier_rate=0.1, outlier_radius_px=30.0)
    n = N
    uv, P, valid, st, uv_t, pc = _run(p)
    flagged = np.asarray(st.outlier)
    se = np.sqrt(0.1 * 0.9 / n)
    assert abs(flagged.mean() - 0.1) < 4 * se
    d = np.linalg.norm(uv - uv_t, axis=1)
    far = d > 5 * 0.5
    # Every outlier is a real jump, and (almost) nothing else is (clipping at the border
    # can shorten a jump; none here: the body is far from the border).
    assert np.array_equal(far, flagged)
    assert d[flagged].min() >= 3.0 - 1e-3 and d[flagged].max() <= 30.0 + 1e-3


def test_outlier_takes_the_depth_of_the_surface_it_lands_on():
    """scene_depth against MuJoCo's rendered depth at random pixels (independent reference)."""
    with tshape.TShapeWorld(CFG) as w:
        q = np.array([0.03, -0.02, 0.5])
        w.set_joint_positions(q)
        depth = w.capture(noisy=False).depth
        T = w.body_pose_cam()
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [INTR.width - 1, INTR.height - 1], (3000, 2)).round()
    # Add pixels around the body, where jumps land on the top face or the background.
    uv_b, _ = w.project_points(w.top_face_points(3000, seed=4), T)
    uv = np.concatenate([uv, (uv_b + rng.normal(0, 15, uv_b.shape)).round()])
    uv = np.clip(uv, 0, [INTR.width - 1, INTR.height - 1])
    Tj = Pose(jnp.asarray(T.R, jnp.float32), jnp.asarray(T.t, jnp.float32))
    z = np.asarray(
        scene_depth(jnp.asarray(uv, jnp.float32), Tj, INTR_A, SceneGeometry.from_config(CFG))
    )
    ref = depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    agree = np.abs(z - ref) < 1.5e-3  # the background quad lies 1 mm under z_B = 0
    # Disagreement only on the body's side faces and anti-aliased rims.
    assert agree.mean() > 0.97, agree.mean()
    on_top = np.abs(ref - z) < 1.5e-3
    assert on_top.sum() > 1000


def test_dropout_rate_matches():
    p = TrackerProfile(dropout_rate=0.15)
    n = N
    _, _, valid, _, _, _ = _run(p)
    assert abs((~valid).mean() - 0.15) < 4 * np.sqrt(0.15 * 0.85 / n)


def test_occlusion_bursts_are_persistent_markov_chains():
    p = TrackerProfile(burst_start_rate=0.05, burst_end_rate=0.25)
    n, steps = 400, 400
    T = _pose()
    pts = sample_top_face(jax.random.key(1), n)

    @jax.jit
    def run(key):
        def body(st, k):
            _, _, valid, st = observe(k, p, T, pts, INTR_A, st)
            return st, valid

        return jax.lax.scan(body, ObsState.init(n), jax.random.split(key, steps))[1]

    valid = np.asarray(run(jax.random.key(3)))[50:]  # drop the transient
    occ = ~valid
    assert abs(occ.mean() - 0.05 / 0.30) < 0.01
    # Mean burst length 1 / end_rate = 4 frames (geometric).
    starts = (occ[1:] & ~occ[:-1]).sum()
    lengths = occ[1:].sum() / max(starts, 1)
    assert abs(lengths - 4.0) < 0.3, lengths


@pytest.mark.parametrize("weight, lo, hi", [(1.0, 0.8, 1.01), (0.0, -0.1, 0.1)])
def test_correlated_depth_noise(weight, lo, hi):
    p = TrackerProfile(
        pixel_sigma_px=0.0, depth_sigma_rel=0.02, depth_corr_weight=weight, depth_corr_px=40.0
    )
    T = _pose()
    a = sample_top_face(jax.random.key(7), 300)
    b = a + jnp.array([0.002, 0.0, 0.0])  # 2 mm apart: about 1 px
    pts = jnp.concatenate([a, b])
    uv_t, pc = _truth(T, np.asarray(pts, float))
    errs = []
    for k in range(40):
        _, P, valid, _ = obs(jax.random.key(k), p, T, pts, INTR_A, ObsState.init(600))
        errs.append(np.asarray(P)[:, 2] / pc[:, 2] - 1)
    e = np.array(errs)
    ea, eb = e[:, :300].ravel(), e[:, 300:].ravel()
    c = np.corrcoef(ea, eb)[0, 1]
    assert lo < c < hi, c
    assert abs(e.std() - 0.02) < 0.003


def test_quantise_and_vmap_over_worlds_and_profiles():
    p = TrackerProfile(pixel_sigma_px=0.3, quantise=True)
    pts = sample_top_face(jax.random.key(2), 64)
    Ts = [_pose((0.0, 0.0, 0.0)), _pose((0.05, 0.05, -1.0)), _pose((-0.05, 0.02, 2.0))]
    Tb = jax.tree.map(lambda *x: jnp.stack(x), *Ts)
    keys = jax.random.split(jax.random.key(0), 3)
    st = jax.vmap(lambda _: ObsState.init(64))(jnp.arange(3))
    uv, P, valid, st2 = jax.jit(jax.vmap(observe, in_axes=(0, None, 0, None, None, 0)))(
        keys, p, Tb, pts, INTR_A, st
    )
    assert uv.shape == (3, 64, 2) and P.shape == (3, 64, 3) and valid.shape == (3, 64)
    np.testing.assert_array_equal(np.asarray(uv), np.round(np.asarray(uv)))
    assert bool(valid.all())
    # vmap over profiles (a sweep cell): pixel sigma as a batched leaf.
    profiles = dataclasses.replace(p, pixel_sigma_px=jnp.array([0.1, 1.0, 3.0]), quantise=False)
    n_leaves = len(jax.tree.leaves(profiles))
    axes = jax.tree.unflatten(jax.tree.structure(profiles), [None] * n_leaves)
    axes = dataclasses.replace(axes, pixel_sigma_px=0)
    uvp, _, _, _ = jax.jit(jax.vmap(observe, in_axes=(None, axes, None, None, None, None)))(
        keys[0], profiles, Ts[0], pts, INTR_A, ObsState.init(64)
    )
    uv_t, _ = _truth(Ts[0], np.asarray(pts, float))
    s = np.asarray(uvp - uv_t[None]).reshape(3, -1).std(axis=1)
    assert s[0] < s[1] < s[2]
