"""so3 against SciPy (float64 reference), at θ = 0, near and at π (float32), and gradients.

Also runs the same value/gradient checks on ``jax.scipy.spatial.transform.Rotation`` to
record why kpservo keeps its own so3: the library passes every value test but its gradients
at the identity are NaN (marked xfail(strict=True): if a JAX release fixes that, this test
turns red and the choice should be revisited).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.scipy.spatial.transform import Rotation as JaxRot
from scipy.spatial.transform import Rotation as SciRot

from kpservo.geometry import so3

_exp = jax.jit(so3.exp)
_log = jax.jit(so3.log)


def _jax_exp(w):
    return JaxRot.from_rotvec(w).as_matrix()


def _jax_log(R):
    return JaxRot.from_matrix(R).as_rotvec()


IMPLS = {
    "kpservo": (so3.exp, so3.log),
    "jax_scipy": (_jax_exp, _jax_log),
}
_GRAD_XFAIL = {"jax_scipy": "jax.scipy Rotation: NaN gradient at the identity"}


def _impl_params(xfail_map=None):
    xfail_map = xfail_map or {}
    return [
        pytest.param(
            name,
            marks=pytest.mark.xfail(strict=True, reason=xfail_map[name])
            if name in xfail_map
            else (),
        )
        for name in IMPLS
    ]


def _angles_near_pi():
    # Offsets from π that float32 can still tell apart from π (π − 1e-7 rounds to π).
    return [0.0, 1e-7, 3e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2]


def _unit_axes(n, seed):
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes[:6] = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [-1, 0, 1], [1, -1, 1]]
    return axes / np.linalg.norm(axes, axis=1, keepdims=True)


def _as_rotation_error_deg(rotvec, R_ref):
    """Angle between SciPy's rotation of ``rotvec`` and R_ref (sign-safe at π)."""
    R = SciRot.from_rotvec(np.asarray(rotvec, np.float64)).as_matrix()
    return np.degrees(np.linalg.norm(SciRot.from_matrix(R.T @ R_ref).as_rotvec()))


@pytest.mark.parametrize("impl", _impl_params())
def test_exp_matches_scipy(impl):
    exp, _ = IMPLS[impl]
    exp = jax.jit(exp)
    rng = np.random.default_rng(0)
    rotvecs = np.concatenate(
        [
            rng.normal(size=(200, 3)),
            1e-5 * rng.normal(size=(20, 3)),
            (np.pi - 1e-6) * _unit_axes(20, 1),
            np.zeros((1, 3)),
        ]
    )
    for rv in rotvecs:
        R = np.asarray(exp(jnp.asarray(rv, jnp.float32)))
        np.testing.assert_allclose(R, SciRot.from_rotvec(rv).as_matrix(), atol=2e-6)


@pytest.mark.parametrize("impl", _impl_params())
@pytest.mark.parametrize("offset", _angles_near_pi())
def test_log_near_pi_matches_scipy(impl, offset):
    _, log = IMPLS[impl]
    log = jax.jit(log)
    for axis in _unit_axes(40, 2):
        rv = (np.pi - offset) * axis
        R_ref = SciRot.from_rotvec(rv).as_matrix()
        r = np.asarray(log(jnp.asarray(R_ref, jnp.float32)), np.float64)
        assert np.all(np.isfinite(r))
        assert np.linalg.norm(r) <= np.pi + 1e-6
        # As rotations (at π, r and −r are the same rotation).
        assert _as_rotation_error_deg(r, R_ref) < 5e-4
        if offset >= 1e-3:  # away from π the vector itself is unique
            np.testing.assert_allclose(r, SciRot.from_matrix(R_ref).as_rotvec(), atol=2e-5)


@pytest.mark.parametrize("impl", _impl_params())
def test_log_matches_scipy_generic_and_small(impl):
    _, log = IMPLS[impl]
    log = jax.jit(log)
    rng = np.random.default_rng(3)
    for scale in [1e-6, 1e-4, 1e-2, 0.5, 1.5, 2.5, 3.0]:
        for axis in _unit_axes(30, 4):
            rv = scale * axis * rng.uniform(0.5, 1.0)
            R_ref = SciRot.from_rotvec(rv).as_matrix()
            r = np.asarray(log(jnp.asarray(R_ref, jnp.float32)), np.float64)
            # float32 R resolves sin θ to ~1e-7 absolute, so compare absolutely.
            np.testing.assert_allclose(r, rv, atol=3e-6)
    np.testing.assert_array_equal(np.asarray(log(jnp.eye(3))), np.zeros(3))


@pytest.mark.parametrize("impl", _impl_params(_GRAD_XFAIL))
def test_gradients_finite_at_identity(impl):
    exp, log = IMPLS[impl]
    J_exp = jax.jit(jax.jacfwd(exp))(jnp.zeros(3))
    J_log = jax.jit(jax.jacrev(log))(jnp.eye(3))
    J_round = jax.jit(jax.jacrev(lambda w: log(exp(w))))(jnp.zeros(3))
    assert np.all(np.isfinite(J_exp)) and np.all(np.isfinite(J_log))
    # d exp / dω at 0 is hat(e_k); d log∘exp / dω = I.
    for k in range(3):
        np.testing.assert_allclose(J_exp[:, :, k], so3.hat(jnp.eye(3)[k]), atol=1e-6)
    np.testing.assert_allclose(J_round, np.eye(3), atol=1e-6)


def test_gradients_match_finite_differences():
    # Central differences of exp in float64 NumPy (SciPy) against the JAX Jacobian.
    rng = np.random.default_rng(5)
    jac = jax.jit(jax.jacfwd(so3.exp))
    h = 1e-6
    for w in [*rng.normal(size=(4, 3)), np.array([1e-4, 0.0, 0.0])]:
        J = np.asarray(jac(jnp.asarray(w, jnp.float32)))
        for k in range(3):
            dw = np.zeros(3)
            dw[k] = h
            fd = (
                SciRot.from_rotvec(w + dw).as_matrix() - SciRot.from_rotvec(w - dw).as_matrix()
            ) / (2 * h)
            np.testing.assert_allclose(J[:, :, k], fd, atol=1e-5)


def test_hat_vee_roundtrip_and_cross():
    a = jnp.array([0.3, -1.2, 2.0])
    b = jnp.array([-0.7, 0.4, 1.1])
    np.testing.assert_allclose(so3.hat(a) @ b, jnp.cross(a, b), atol=1e-6)
    np.testing.assert_allclose(so3.vee(so3.hat(a)), a, atol=1e-7)


_finite = st.floats(-1.0, 1.0, allow_nan=False, width=32)


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(_finite, _finite, _finite).filter(lambda v: np.linalg.norm(v) > 1e-3),
    st.one_of(
        st.floats(0.0, np.pi),
        st.floats(np.pi - 1e-3, np.pi),
        st.floats(0.0, 1e-3),
    ),
)
def test_exp_log_roundtrip_property(axis, angle):
    axis = np.asarray(axis, np.float64)
    rv = angle * axis / np.linalg.norm(axis)
    R = _exp(jnp.asarray(rv, jnp.float32))
    R64 = SciRot.from_rotvec(rv).as_matrix()
    np.testing.assert_allclose(np.asarray(R), R64, atol=2e-6)
    r = np.asarray(_log(R), np.float64)
    assert np.all(np.isfinite(r))
    # exp(log(R)) = R as rotations, and log(exp(r)) = r away from π.
    assert _as_rotation_error_deg(r, R64) < 5e-4
    if angle < np.pi - 1e-3:
        np.testing.assert_allclose(r, rv, atol=5e-6)
    assert float(so3.angle(R)) == pytest.approx(np.linalg.norm(r), abs=1e-6)
