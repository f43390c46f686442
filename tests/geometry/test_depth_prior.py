"""The data-driven depth prior (``geometry.depth_prior``, ``estimate_pose_reprojection``'s
``prior_adapt`` / ``prior_probe_rel`` / ``depth_model``): a frame whose depth is off by a
systematic scale (a depth-to-colour time offset, a sensor bias) gets a weaker prior and a
better pose than under the fixed strong prior; a consistent frame keeps the strong prior and
the same pose."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpservo.geometry import depth_prior
from kpservo.geometry.reprojection import ReprojectionNoise, estimate_pose_reprojection
from kpservo.geometry.se3 import Pose

FX, FY, CX, CY = 520.0, 520.0, 320.0, 240.0
NOISE = ReprojectionNoise.default(sigma_px=0.5, depth_sigma_rel=0.0015, huber_px=2.0)


def scene(depth_scale: float, seed: int = 0):
    """300 points 1-3 m away, the camera turned (2°, −3°, 1°) and moved (5, −2, 3) cm, pixel
    noise 0.5 px, depth noise 0.1 % of z, frame 1's depth times depth_scale."""
    rng = np.random.default_rng(seed)
    uv0 = rng.uniform([20, 20], [620, 460], (300, 2))
    z0 = rng.uniform(1.0, 3.0, 300)
    P = np.column_stack([(uv0[:, 0] - CX) / FX * z0, (uv0[:, 1] - CY) / FY * z0, z0])
    R = Rotation.from_rotvec(np.radians([2.0, -3.0, 1.0])).as_matrix()
    t = np.array([0.05, -0.02, 0.03])
    X = P @ R.T + t
    uv = np.column_stack([FX * X[:, 0] / X[:, 2] + CX, FY * X[:, 1] / X[:, 2] + CY])
    uv = uv + rng.normal(0.0, 0.5, uv.shape)
    z = X[:, 2] * depth_scale * (1.0 + rng.normal(0.0, 1e-3, 300))
    return P, uv, z, R, t


@functools.partial(jax.jit, static_argnames=("depth_model",))
def _fit(P, uv, z, prior_adapt, prior_probe_rel, depth_model):
    return estimate_pose_reprojection(
        jax.random.key(0), P, uv, z, jnp.ones(len(P), bool),
        jnp.asarray([FX, FY, CX, CY], jnp.float32), noise=NOISE, threshold=0.1,
        prior_adapt=prior_adapt, prior_probe_rel=prior_probe_rel, depth_model=depth_model,
    )  # fmt: skip


def fit(P, uv, z, prior_adapt=None, prior_probe_rel=0.0, depth_model="none"):
    """The jitted fit; prior_adapt None and depth_model "none": the fixed prior."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    a = None if prior_adapt is None else f32(prior_adapt)
    res = _fit(f32(P), f32(uv), f32(z), a, f32(prior_probe_rel), depth_model)
    assert bool(res.ok)
    return np.asarray(res.pose.R, np.float64), np.asarray(res.pose.t, np.float64)


def errors(pose, R, t) -> tuple[float, float]:
    """-> (rotation error, degrees; translation error, metres)."""
    dR = pose[0] @ R.T
    return float(np.degrees(Rotation.from_matrix(dR).magnitude())), float(
        np.linalg.norm(pose[1] - t)
    )


ADAPTIVE = (
    dict(prior_adapt=1.0),
    dict(prior_adapt=1.0, prior_probe_rel=0.03),
    dict(depth_model="affine", prior_probe_rel=0.03),
)


@pytest.mark.parametrize("kw", ADAPTIVE, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()))
def test_depth_off_by_2_percent_the_adaptive_prior_beats_the_fixed_one(kw):
    P, uv, z, R, t = scene(depth_scale=1.02)
    e_fixed = errors(fit(P, uv, z), R, t)
    e_adapt = errors(fit(P, uv, z, **kw), R, t)
    # the fixed strong prior follows the depth: centimetres of translation along the rays
    assert e_fixed[1] > 0.02, e_fixed
    assert e_adapt[1] < 0.3 * e_fixed[1], (e_fixed, e_adapt)


@pytest.mark.parametrize("kw", ADAPTIVE, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()))
def test_consistent_depth_the_adaptive_prior_agrees_with_the_fixed_one(kw):
    P, uv, z, R, t = scene(depth_scale=1.0)
    e_fixed = errors(fit(P, uv, z), R, t)
    e_adapt = errors(fit(P, uv, z, **kw), R, t)
    assert e_fixed[1] < 1e-3, e_fixed
    assert abs(e_adapt[1] - e_fixed[1]) < 5e-4 and abs(e_adapt[0] - e_fixed[0]) < 0.02, (
        e_fixed,
        e_adapt,
    )


def test_robust_scale_and_nuisance_recover_what_was_put_in():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.6, 0.6, (400, 2))
    f_true = 0.02 + 0.01 * xy[:, 0] - 0.005 * xy[:, 1]
    e = f_true + rng.normal(0.0, 1e-3, 400)
    e[:20] = 0.5  # gross outliers, left out by the trim
    mask = np.ones(400, bool)
    mask[-50:] = False
    e[-50:] = np.nan  # rows outside the mask may hold anything
    e, xy, mask = jnp.asarray(e), jnp.asarray(xy), jnp.asarray(mask)
    f = np.asarray(depth_prior.depth_nuisance(jnp.where(mask, e, 0.0), mask, xy, "affine"))
    np.testing.assert_allclose(f[20:-50], f_true[20:-50], atol=5e-4)
    s = float(depth_prior.robust_scale(jnp.where(mask, e, 0.0), mask, "abs"))
    assert 0.02 < s < 0.035, s  # about zero: the bias counts
    assert float(depth_prior.robust_scale(jnp.where(mask, e, 0.0), mask, "mad")) < 0.01
    # no rows: zero, not NaN
    none = jnp.zeros(400, bool)
    assert float(depth_prior.robust_scale(e, none)) == 0.0
    assert np.all(np.asarray(depth_prior.depth_nuisance(e, none, xy, "affine")) == 0.0)


def test_residuals_are_zero_at_the_true_pose_of_exact_depth():
    P, _, _, R, t = scene(1.0)
    z = (P @ R.T + t)[:, 2]
    e, ok = depth_prior.relative_depth_residuals(
        jnp.asarray(P), jnp.asarray(z), jnp.ones(len(P), bool), Pose(jnp.asarray(R), jnp.asarray(t))
    )
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(np.asarray(e), 0.0, atol=1e-6)
