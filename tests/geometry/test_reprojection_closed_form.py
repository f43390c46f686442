"""The closed-form reprojection fit (analytic normal equations, one pass per LM step, unrolled
LDLᵀ) against the reference it replaced (``_reprojection_reference.py``: jacfwd, LU solve).

In float64 both compute the same function, so they agree to ~1e-9; in float32 the flat optimum
lets rounding move the answer by ~1e-5, for the reference too, so there each is held to the
float64 answer instead.
"""

import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.geometry import reprojection, so3
from kpservo.geometry.se3 import Pose

_spec = importlib.util.spec_from_file_location(
    "_reprojection_reference", Path(__file__).with_name("_reprojection_reference.py")
)
ref = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = ref  # its dataclasses look their module up by name
_spec.loader.exec_module(ref)

INTR = np.array([600.0, 600.0, 320.0, 200.0])


def _problem(seed, n=96, outliers=0.2):
    r = np.random.default_rng(seed)
    P = np.c_[r.uniform(-0.2, 0.2, (n, 2)), 1.0 + r.uniform(-0.02, 0.02, n)]
    R = np.asarray(so3.exp(jnp.asarray(r.normal(size=3) * 0.2, jnp.float32)), np.float64)
    t = r.normal(size=3) * 0.05
    X = P @ R.T + t
    uv = np.c_[600 * X[:, 0] / X[:, 2] + 320, 600 * X[:, 1] / X[:, 2] + 200]
    uv += r.normal(size=(n, 2)) * 0.5
    out = r.uniform(size=n) < outliers
    uv[out] += r.uniform(-30, 30, (out.sum(), 2))
    z = X[:, 2] * (1 + 0.01 * r.normal(size=n))
    z[r.uniform(size=n) < 0.1] = 0.0  # no depth reading
    valid = r.uniform(size=n) > 0.05
    start_R = np.asarray(so3.exp(jnp.asarray([0.01, 0.02, 0.0], jnp.float32)), np.float64) @ R
    return P, uv, z, valid, (start_R, t + 0.01)


def _starts(start, dtype):
    Rs, ts = start
    return Pose(jnp.asarray(Rs, dtype)[None], jnp.asarray(ts, dtype)[None])


@pytest.mark.parametrize("seed", range(4))
def test_refine_equals_the_reference_in_float64(seed):
    P, uv, z, valid, start = _problem(seed)
    with jax.enable_x64(True):
        args = tuple(jnp.asarray(x, jnp.float64) for x in (P, uv, z))
        kw = dict(iterations=8)
        a = ref.refine_pose_reprojection(
            *args, valid, jnp.asarray(INTR), _starts(start, jnp.float64), **kw
        )
        b = reprojection.refine_pose_reprojection(
            *args, valid, jnp.asarray(INTR), _starts(start, jnp.float64), **kw
        )
        np.testing.assert_allclose(b.pose.R, a.pose.R, atol=1e-9)
        np.testing.assert_allclose(b.pose.t, a.pose.t, atol=1e-9)
        np.testing.assert_allclose(b.cost, a.cost, rtol=1e-9)
        assert int(b.num_used) == int(a.num_used) and bool(b.ok) == bool(a.ok)


@pytest.mark.parametrize("seed", range(4))
def test_estimate_equals_the_reference_in_float64(seed):
    P, uv, z, valid, _ = _problem(seed)
    with jax.enable_x64(True):
        args = tuple(jnp.asarray(x, jnp.float64) for x in (P, uv, z))
        key = jax.random.key(seed)
        a = ref.estimate_pose_reprojection(key, *args, valid, jnp.asarray(INTR))
        b = reprojection.estimate_pose_reprojection(key, *args, valid, jnp.asarray(INTR))
        np.testing.assert_allclose(b.pose.R, a.pose.R, atol=1e-8)
        np.testing.assert_allclose(b.pose.t, a.pose.t, atol=1e-8)
        assert bool(b.ok) == bool(a.ok)
        np.testing.assert_array_equal(b.inliers, a.inliers)


def test_float32_within_rounding_of_the_float64_answer():
    worst_new = worst_old = 0.0
    for seed in range(6):
        P, uv, z, valid, start = _problem(seed, outliers=0.0)
        with jax.enable_x64(True):
            exact = ref.refine_pose_reprojection(
                *(jnp.asarray(x, jnp.float64) for x in (P, uv, z)), valid,
                jnp.asarray(INTR), _starts(start, jnp.float64),
            )  # fmt: skip
            exact = (np.asarray(exact.pose.R), np.asarray(exact.pose.t))
        f32 = tuple(jnp.asarray(x, jnp.float32) for x in (P, uv, z))
        intr32 = jnp.asarray(INTR, jnp.float32)
        for impl, name in ((reprojection, "new"), (ref, "old")):
            r = impl.refine_pose_reprojection(*f32, valid, intr32, _starts(start, jnp.float32))
            err = float(
                np.max(np.abs(np.asarray(r.pose.R) - exact[0]))
                + np.max(np.abs(np.asarray(r.pose.t) - exact[1]))
            )
            if name == "new":
                worst_new = max(worst_new, err)
            else:
                worst_old = max(worst_old, err)
    # Measured: new ≤ 3e-6, the reference ≤ 2.2e-5 (float32 rounding on a flat optimum).
    assert worst_new < 1e-4, (worst_new, worst_old)


def test_unrolled_and_looped_steps_agree():
    P, uv, z, valid, start = _problem(11)
    args = tuple(jnp.asarray(x, jnp.float32) for x in (P, uv, z))
    kw = dict(iterations=4)
    a = reprojection.refine_pose_reprojection(
        *args, valid, jnp.asarray(INTR, jnp.float32), _starts(start, jnp.float32), **kw
    )
    b = reprojection.refine_pose_reprojection(
        *args, valid, jnp.asarray(INTR, jnp.float32), _starts(start, jnp.float32), unroll=True,
        **kw,
    )  # fmt: skip
    np.testing.assert_allclose(b.pose.R, a.pose.R, atol=2e-6)
    np.testing.assert_allclose(b.pose.t, a.pose.t, atol=2e-6)


def test_the_estimator_with_its_lm_steps_written_out_agrees_with_the_loops():
    P, uv, z, valid, _ = _problem(5)
    args = [jnp.asarray(x, jnp.float32) for x in (P, uv, z)]
    call = lambda **kw: reprojection.estimate_pose_reprojection(
        jax.random.key(0), *args, jnp.asarray(valid), jnp.asarray(INTR, jnp.float32),
        num_hypotheses=64, **kw,
    )  # fmt: skip
    a, b = call(), call(unroll_lm=True)
    assert bool(a.ok) and bool(b.ok)
    np.testing.assert_array_equal(np.asarray(b.inliers), np.asarray(a.inliers))
    np.testing.assert_allclose(b.pose.R, a.pose.R, atol=2e-6)
    np.testing.assert_allclose(b.pose.t, a.pose.t, atol=2e-6)


def test_the_materialized_pass_gives_the_fused_fit():
    P, uv, z, valid, start = _problem(12)
    args = tuple(jnp.asarray(x, jnp.float32) for x in (P, uv, z))
    fit = lambda lm_pass: reprojection.refine_pose_reprojection(
        *args, valid, jnp.asarray(INTR, jnp.float32), _starts(start, jnp.float32),
        iterations=6, lm_pass=lm_pass,
    )  # fmt: skip
    a, b = fit("fused"), fit("materialized")
    np.testing.assert_allclose(b.pose.R, a.pose.R, atol=2e-6)
    np.testing.assert_allclose(b.pose.t, a.pose.t, atol=2e-6)
    with pytest.raises(ValueError, match="lm_pass"):
        fit("other")
