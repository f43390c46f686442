"""Pose group axioms (Hypothesis) and the adjoint against its defining identity."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from kpservo.geometry import Pose, so3

_f = st.floats(-3.0, 3.0, allow_nan=False, width=32)
_pose_exp = jax.jit(Pose.exp)
_xi = st.tuples(*([_f] * 6)).map(lambda v: _pose_exp(jnp.asarray(v, jnp.float32)))


@jax.jit
def _axioms(a, b, c):
    ident = Pose.identity()
    pairs = [
        (a @ ident, a),
        (ident @ a, a),
        (a @ a.inverse(), ident),
        (a.inverse() @ a, ident),
        ((a @ b) @ c, a @ (b @ c)),
        ((a @ b).inverse(), b.inverse() @ a.inverse()),
    ]
    return pairs, jnp.linalg.det((a @ b).R)


def _close(a: Pose, b: Pose, atol=2e-5):
    np.testing.assert_allclose(a.R, b.R, atol=atol)
    np.testing.assert_allclose(a.t, b.t, atol=atol * 10)


@settings(max_examples=60, deadline=None)
@given(_xi, _xi, _xi)
def test_group_axioms(a, b, c):
    pairs, det = _axioms(a, b, c)
    for lhs, rhs in pairs:
        _close(lhs, rhs)
    np.testing.assert_allclose(det, 1.0, atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(_xi, _xi, st.tuples(_f, _f, _f))
def test_apply_compose_relative(a, b, p):
    p = jnp.asarray(p, jnp.float32)
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-4)
    d = a.relative_to(b)
    _close(d @ b, a, atol=5e-5)
    np.testing.assert_allclose(Pose.from_matrix(a.as_matrix()).R, a.R)


@settings(max_examples=30, deadline=None)
@given(_xi, st.tuples(*([_f] * 6)))
def test_adjoint_identity(a, xi):
    # Ad_T ξ^ = T ξ^ T⁻¹ for a twist ξ = [ω; ν] (4×4 matrix form).
    xi = jnp.asarray(xi, jnp.float32)

    def wedge(x):
        top = jnp.concatenate([so3.hat(x[:3]), x[3:, None]], axis=1)
        return jnp.concatenate([top, jnp.zeros((1, 4))], axis=0)

    T = a.as_matrix()
    lhs = wedge(a.adjoint() @ xi)
    rhs = T @ wedge(xi) @ jnp.linalg.inv(T)
    np.testing.assert_allclose(lhs, rhs, atol=2e-4)


def test_log_exp_inverse():
    xi = jnp.array([0.1, -0.2, 0.3, 1.0, 2.0, -3.0])
    np.testing.assert_allclose(Pose.exp(xi).log(), xi, atol=1e-6)
