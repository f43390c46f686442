"""Ray-aware refinement: exact on noise-free data, beats plain KU where depth noise leaks into
in-plane motion (tilted plane), ignores masked rows, stays finite when underdetermined."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from geometry_refs import random_rotation, rotation_error_deg
from scipy.spatial.transform import Rotation as SciRot

from kpservo.geometry import Pose, kabsch_umeyama
from kpservo.geometry.refine import RayNoise, refine_pose_ray_aware

NOISE = RayNoise(depth_rel=0.02, pixel_sigma=0.3, focal_px=600.0)
_refine = jax.jit(refine_pose_ray_aware)
_refine_batch = jax.jit(jax.vmap(refine_pose_ray_aware, in_axes=(0, 0, 0, 0, None)))


def _bench_module():
    path = Path(__file__).resolve().parents[2] / "scripts" / "bench_geometry.py"
    spec = importlib.util.spec_from_file_location("bench_geometry", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_noise_free_converges_to_truth():
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.1, 0.1, size=(60, 3)) + np.array([0, 0, 1.0])
    R = random_rotation(rng)
    R = SciRot.from_rotvec(0.3 * SciRot.from_matrix(R).as_rotvec()).as_matrix()
    t = np.array([0.05, -0.02, 0.03])
    Q = (P - [0, 0, 1.0]) @ R.T + [0, 0, 1.0] + t
    init = Pose(
        jnp.asarray(SciRot.from_rotvec([0.02, -0.01, 0.015]).as_matrix() @ R, jnp.float32),
        jnp.asarray(t + 0.01, jnp.float32),
    )
    out = _refine(
        jnp.asarray(P, jnp.float32), jnp.asarray(Q, jnp.float32), jnp.ones(60, bool), init, NOISE
    )
    assert rotation_error_deg(out.R, R) < 2e-3
    t_true = t + np.array([0, 0, 1.0]) - R @ np.array([0, 0, 1.0])
    np.testing.assert_allclose(out.t, t_true, atol=2e-5)


def test_beats_plain_kabsch_on_tilted_plane():
    bench = _bench_module()
    rng = np.random.default_rng(1)
    P, Q, R, n1 = bench._tilted_plane_frames(rng, 60, 150, 30.0, 0.02, 0.3, 600.0, 0.1)
    P, Q = jnp.asarray(P), jnp.asarray(Q)
    ku = jax.jit(jax.vmap(lambda p, q: kabsch_umeyama(p, q).pose))(P, Q)
    gn = _refine_batch(P, Q, jnp.ones(P.shape[:2], bool), ku, NOISE)

    def about_normal(pose):
        dR = np.einsum("bij,bkj->bik", np.asarray(pose.R, np.float64), R)
        return np.abs(np.degrees(np.einsum("bi,bi->b", SciRot.from_matrix(dR).as_rotvec(), n1)))

    e_ku, e_gn = about_normal(ku), about_normal(gn)
    assert np.median(e_gn) < 0.5 * np.median(e_ku), (np.median(e_gn), np.median(e_ku))
    assert np.percentile(e_gn, 90) < 0.6 * np.percentile(e_ku, 90)


def test_masked_rows_ignored_and_underdetermined_finite():
    rng = np.random.default_rng(2)
    bench = _bench_module()
    P, Q, _, _ = bench._tilted_plane_frames(rng, 1, 40, 30.0, 0.02, 0.3, 600.0, 0.1)
    P, Q = P[0], Q[0]
    mask = np.ones(40, bool)
    mask[[3, 8, 30]] = False
    init = kabsch_umeyama(jnp.asarray(P), jnp.asarray(Q), jnp.asarray(mask, jnp.float32)).pose
    a = _refine(jnp.asarray(P), jnp.asarray(Q), jnp.asarray(mask), init, NOISE)
    P2, Q2 = P.copy(), Q.copy()
    P2[3], Q2[8], P2[30] = np.nan, np.inf, -1e30
    b = _refine(jnp.asarray(P2), jnp.asarray(Q2), jnp.asarray(mask), init, NOISE)
    np.testing.assert_array_equal(np.asarray(a.R), np.asarray(b.R))
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t))
    two = np.zeros(40, bool)
    two[:2] = True
    for m in (two, np.zeros(40, bool)):
        c = _refine(jnp.asarray(P), jnp.asarray(Q), jnp.asarray(m), init, NOISE)
        assert np.all(np.isfinite(np.asarray(c.R))) and np.all(np.isfinite(np.asarray(c.t)))
        assert np.linalg.det(np.asarray(c.R, np.float64)) == pytest.approx(1.0, abs=1e-4)
