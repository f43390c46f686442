"""Reprojection-based pose refinement: exact recovery, robustness to ray-correlated depth error,
finite output and honest ``ok`` on degenerate input, vmappable."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpservo.geometry import kabsch_umeyama, so3
from kpservo.geometry.pinhole import project_points
from kpservo.geometry.reprojection import ReprojectionNoise, refine_pose_reprojection
from kpservo.geometry.se3 import Pose

INTR = np.array([480.0, 480.0, 319.5, 199.5])


def _scene(seed: int, n: int = 150, tilt_deg: float = 30.0):
    """Points on a tilted 20 cm patch 1 m in front of the camera, a true motion, and pixels."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.1, 0.1, (n, 2))
    R_plane = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix()
    P = (R_plane @ np.c_[xy, np.zeros(n)].T).T + [0.0, 0.0, 1.0]
    R = Rotation.from_rotvec(R_plane[:, 2] * np.radians(rng.uniform(-20, 20))).as_matrix()
    t = rng.normal(0, 0.02, 3)
    Q = P @ R.T + t
    uv = np.asarray(project_points(Q, *INTR))
    return rng, P, R, t, Q, uv


def _starts(*poses):
    return Pose(
        jnp.stack([jnp.asarray(p[0], jnp.float32) for p in poses]),
        jnp.stack([jnp.asarray(p[1], jnp.float32) for p in poses]),
    )


def _rot_err_deg(Ra, Rb):
    return float(
        np.degrees(np.linalg.norm(Rotation.from_matrix(np.asarray(Ra).T @ Rb).as_rotvec()))
    )


def test_exact_data_recovers_the_pose_from_a_perturbed_start():
    _, P, R, t, Q, uv = _scene(0)
    R0 = Rotation.from_rotvec([0.03, -0.02, 0.05]).as_matrix() @ R
    res = refine_pose_reprojection(
        P, uv, Q[:, 2], np.ones(len(P), bool), INTR, _starts((R0, t + 0.01)),
        noise=ReprojectionNoise.default(), iterations=15,
    )  # fmt: skip
    assert bool(res.ok) and int(res.num_used) == len(P)
    assert _rot_err_deg(res.pose.R, R) < 0.01
    np.testing.assert_allclose(np.asarray(res.pose.t), t, atol=2e-4)
    assert float(res.rms_px) < 0.05


@pytest.mark.parametrize("seed", range(4))
def test_beats_kabsch_under_static_ray_correlated_depth_error(seed):
    """The reference depth carries a smooth ~1 % error along the rays (a stereo camera's static
    bias); the current frame's depth its own: KU on back-projections turns it into rotation
    error, the pixels do not."""
    rng, P, R, t, Q, uv = _scene(seed)
    uv_n = uv + rng.normal(0, 0.3, uv.shape)

    def biased(X):  # smooth relative error field over the image, ~1 % RMS
        uvx = np.asarray(project_points(X, *INTR))
        a, b, c = rng.normal(0, 1, 3)
        e = 0.01 * (a * np.sin(uvx[:, 0] / 40.0 + b) + np.cos(uvx[:, 1] / 30.0 + c)) / 1.2
        return X * (1.0 + e)[:, None]  # along the ray: scale the point

    P_ref, Q_obs = biased(P), biased(Q)
    ku = kabsch_umeyama(jnp.asarray(P_ref, jnp.float32), jnp.asarray(Q_obs, jnp.float32))
    res = refine_pose_reprojection(
        P_ref, uv_n, Q_obs[:, 2], np.ones(len(P), bool), INTR,
        _starts((ku.pose.R, ku.pose.t)), noise=ReprojectionNoise.default(sigma_px=0.3),
    )  # fmt: skip
    e_ku, e_rp = _rot_err_deg(ku.pose.R, R), _rot_err_deg(res.pose.R, R)
    assert bool(res.ok)
    # Measured on seeds 0-7: KU 2.5-13°, reprojection 0.13-0.52°.
    assert e_rp < 0.25 * e_ku, (e_rp, e_ku)
    assert e_rp < 0.75


def test_the_lower_cost_start_wins():
    _, P, R, t, Q, uv = _scene(1)
    far = (Rotation.from_rotvec([0.0, 0.0, 2.5]).as_matrix() @ R, t + 0.2)
    res = refine_pose_reprojection(
        P, uv, Q[:, 2], np.ones(len(P), bool), INTR, _starts(far, (R, t)),
        noise=ReprojectionNoise.default(), iterations=3,
    )  # fmt: skip
    assert int(res.start) == 1 and _rot_err_deg(res.pose.R, R) < 1e-3


def test_outliers_are_downweighted():
    """Gross pixel outliers that RANSAC missed: Huber keeps the pose, plain least squares not."""
    rng, P, R, t, Q, uv = _scene(2)
    bad = rng.random(len(P)) < 0.15
    uv_o = uv + rng.normal(0, 0.3, uv.shape)
    uv_o[bad] += rng.uniform(20, 60, (bad.sum(), 2))
    start = _starts((Rotation.from_rotvec([0.0, 0.02, 0.03]).as_matrix() @ R, t + 0.01))
    errs = {}
    for name, huber in [("huber", 2.0), ("plain", np.inf)]:
        res = refine_pose_reprojection(
            P, uv_o, Q[:, 2], np.ones(len(P), bool), INTR, start,
            noise=ReprojectionNoise.default(sigma_px=0.3, huber_px=huber), iterations=20,
        )  # fmt: skip
        errs[name] = _rot_err_deg(res.pose.R, R)
    assert errs["huber"] < 0.5 * errs["plain"], errs
    assert errs["huber"] < 0.2, errs


def test_degenerate_inputs_stay_finite_and_say_not_ok():
    _, P, R, t, Q, uv = _scene(3, n=10)
    start = _starts((R, t))
    nan_uv = uv.copy()
    nan_uv[:] = np.nan
    for valid, uvx in [
        (np.zeros(10, bool), uv),
        (np.arange(10) < 3, uv),
        (np.ones(10, bool), nan_uv),
    ]:
        res = refine_pose_reprojection(
            P, uvx, Q[:, 2], valid, INTR, start, noise=ReprojectionNoise.default()
        )
        assert not bool(res.ok)
        assert np.all(np.isfinite(np.asarray(res.pose.R))) and np.all(
            np.isfinite(np.asarray(res.pose.t))
        )
    # Points behind the camera after the start pose are dropped, not used with a negative z.
    flip = _starts((so3.rot_x(np.pi), np.zeros(3)))
    res = refine_pose_reprojection(
        P, uv, Q[:, 2], np.ones(10, bool), INTR, flip, noise=ReprojectionNoise.default()
    )
    assert np.all(np.isfinite(np.asarray(res.pose.R)))


def test_vmaps_over_problems():
    scenes = [_scene(s) for s in range(3)]
    P = jnp.stack([jnp.asarray(s[1], jnp.float32) for s in scenes])
    uv = jnp.stack([jnp.asarray(s[5], jnp.float32) for s in scenes])
    z = jnp.stack([jnp.asarray(s[4][:, 2], jnp.float32) for s in scenes])
    starts = Pose(jnp.broadcast_to(jnp.eye(3), (3, 1, 3, 3)), jnp.zeros((3, 1, 3)))

    def one(a, b, c, s):
        valid = jnp.ones(a.shape[0], bool)
        noise = ReprojectionNoise.default()
        return refine_pose_reprojection(a, b, c, valid, INTR, s, noise=noise, iterations=20)

    f = jax.jit(jax.vmap(one))
    res = f(P, uv, z, starts)
    for i, s in enumerate(scenes):
        assert _rot_err_deg(res.pose.R[i], s[2]) < 0.01


# ---- the estimator: RANSAC-KU, then the fit on pixels -------------------------------------


def _estimate(P, uv, z, valid, prev=None, prev_ok=False, **kw):
    from kpservo.geometry.reprojection import estimate_pose_reprojection

    return estimate_pose_reprojection(
        jax.random.key(0), jnp.asarray(P, jnp.float32), jnp.asarray(uv, jnp.float32),
        jnp.asarray(z, jnp.float32), jnp.asarray(valid), INTR, prev, prev_ok, **kw,
    )  # fmt: skip


def test_estimator_recovers_the_pose_with_outliers_and_static_depth_error():
    rng, P, R, t, Q, uv = _scene(3, n=200)
    # reference depth off along its rays by a smooth (static) 2 mm field, current depth 0.3 %
    P_ref = P * (1.0 + 0.002 * np.sin(P[:, :1] * 40.0))
    z = Q[:, 2] * (1.0 + 0.003 * rng.standard_normal(len(P)))
    bad = rng.random(len(P)) < 0.2  # 20 % gross outliers in the pixels
    uv_obs = np.where(bad[:, None], uv + rng.uniform(15, 40, (len(P), 2)), uv)
    z = np.where(bad, z * 1.1, z)
    res = _estimate(P_ref, uv_obs, z, np.ones(len(P), bool))
    assert bool(res.ok)
    inl = np.asarray(res.inliers)
    assert not inl[bad].any() and inl[~bad].mean() > 0.95
    ku = Rotation.from_matrix(np.asarray(res.ku_pose.R))
    assert _rot_err_deg(res.pose.R, R) < 0.5 * _rot_err_deg(ku.as_matrix(), R) + 0.02
    assert float(res.rms_px) < 0.5


def test_estimator_uses_points_without_depth_and_the_previous_pose():
    _, P, R, t, Q, uv = _scene(5, n=120)
    z = np.where(np.arange(len(P)) % 2 == 0, Q[:, 2], 0.0)  # half the readings missing
    res = _estimate(P, uv, z, np.ones(len(P), bool))
    assert bool(res.ok) and int(res.num_inliers) == len(P)  # pixels alone count as inliers
    assert _rot_err_deg(res.pose.R, R) < 0.02
    # no depth at all: RANSAC-KU fails, the previous pose starts the pixel fit, which counts
    # only where asked (by default a frame without depth is not a trusted pose)
    R_prev = Rotation.from_rotvec([0.01, 0.0, -0.01]).as_matrix() @ R
    prev = Pose(jnp.asarray(R_prev, jnp.float32), jnp.asarray(t + 0.003, jnp.float32))
    res2 = _estimate(P, uv, np.zeros(len(P)), np.ones(len(P), bool), prev, True,
                     require_depth=False)  # fmt: skip
    assert not bool(res2.ku_ok) and bool(res2.ok)
    assert _rot_err_deg(res2.pose.R, R) < 0.05
    held = _estimate(P, uv, np.zeros(len(P)), np.ones(len(P), bool), prev, True)
    assert not bool(held.ok) and int(held.num_inliers) == 0
    res3 = _estimate(P, uv, np.zeros(len(P)), np.ones(len(P), bool))  # ... and without it
    assert np.all(np.isfinite(np.asarray(res3.pose.R)))


def test_estimator_is_finite_and_not_ok_on_degenerate_input():
    _, P, R, t, Q, uv = _scene(6, n=40)
    nan = np.full_like(P, np.nan)
    for args in (
        (P, uv, Q[:, 2], np.zeros(len(P), bool)),  # nothing valid
        (nan, uv, Q[:, 2], np.ones(len(P), bool)),  # NaN reference
        (P[:3], uv[:3], Q[:3, 2], np.ones(3, bool)),  # too few points
    ):
        res = _estimate(*args)
        assert not bool(res.ok) and int(res.num_inliers) == 0
        for leaf in jax.tree.leaves(res):
            assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    with pytest.raises(ValueError, match="P_ref"):
        _estimate(P, uv[:5], Q[:, 2], np.ones(len(P), bool))


def test_estimator_vmaps_over_frames():
    from kpservo.geometry.reprojection import estimate_pose_reprojection

    scenes = [_scene(s, n=64) for s in (7, 8, 9)]
    P = jnp.asarray(np.stack([sc[1] for sc in scenes]), jnp.float32)
    uv = jnp.asarray(np.stack([sc[5] for sc in scenes]), jnp.float32)
    z = jnp.asarray(np.stack([sc[4][:, 2] for sc in scenes]), jnp.float32)
    f = jax.jit(jax.vmap(lambda k, a, b, c: estimate_pose_reprojection(
        k, a, b, c, jnp.ones(64, bool), INTR)))  # fmt: skip
    res = f(jax.random.split(jax.random.key(1), 3), P, uv, z)
    for i, sc in enumerate(scenes):
        assert bool(res.ok[i]) and _rot_err_deg(res.pose.R[i], sc[2]) < 0.02


def test_ray_depth_samples_read_the_reference_depth_through_a_pose():
    from kpservo.geometry.reprojection import ray_depth_samples

    _, P, R, t, Q, _ = _scene(10, n=50)
    rays = P / P[:, 2:3]
    np.testing.assert_allclose(ray_depth_samples(Q, R, t, rays), P[:, 2], atol=1e-12)
    got = ray_depth_samples(jnp.asarray(Q), jnp.asarray(R), jnp.asarray(t), jnp.asarray(rays))
    np.testing.assert_allclose(np.asarray(got), P[:, 2], atol=1e-5)
