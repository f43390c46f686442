"""The shared convention homes: rotation constructors, NumPy poses, SE(2), the pinhole, the codec.

Each is checked against an independent formula or the JAX core it stands beside.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpservo.geometry import se2, so3
from kpservo.geometry.pinhole import back_project_points, project_points
from kpservo.geometry.se3 import Pose, compose_np, inverse_np
from kpservo.rgbd import Intrinsics, depth_to_mm, mm_to_depth

ANGLES = [-3.0, -1.2, 0.0, 0.3, 2.9]


@pytest.mark.parametrize("theta", ANGLES)
def test_rot_x_rot_z_match_scipy_and_jax(theta):
    np.testing.assert_allclose(
        so3.rot_x(theta), Rotation.from_rotvec([theta, 0, 0]).as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(
        so3.rot_z(theta), Rotation.from_rotvec([0, 0, theta]).as_matrix(), atol=1e-12
    )
    assert so3.rot_z(theta).dtype == np.float64
    Rj = so3.rot_z(jnp.float32(theta))
    assert isinstance(Rj, jnp.ndarray) and Rj.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(Rj), so3.rot_z(theta), atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(so3.rot_x(jnp.float32(theta))), so3.rot_x(theta), atol=1e-6
    )


@pytest.mark.parametrize("theta", ANGLES)
def test_axis_angle_matrix_is_so3_exp(theta):
    axis = np.array([0.3, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    R = so3.axis_angle_matrix(axis, theta)
    np.testing.assert_allclose(R, Rotation.from_rotvec(axis * theta).as_matrix(), atol=1e-12)
    Rj = so3.axis_angle_matrix(jnp.asarray(axis, jnp.float32), jnp.float32(theta))
    np.testing.assert_allclose(
        np.asarray(Rj), np.asarray(so3.exp(jnp.asarray(axis * theta, jnp.float32))), atol=2e-6
    )


def test_numpy_pose_compose_inverse_match_jax_pose():
    rng = np.random.default_rng(0)
    a = Pose(Rotation.random(random_state=1).as_matrix(), rng.normal(size=3))
    b = Pose(Rotation.random(random_state=2).as_matrix(), rng.normal(size=3))
    ab = compose_np(a, b)
    assert ab.R.dtype == np.float64
    ja = Pose(jnp.asarray(a.R, jnp.float32), jnp.asarray(a.t, jnp.float32))
    jb = Pose(jnp.asarray(b.R, jnp.float32), jnp.asarray(b.t, jnp.float32))
    np.testing.assert_allclose(ab.R, np.asarray((ja @ jb).R), atol=1e-5)
    np.testing.assert_allclose(ab.t, np.asarray((ja @ jb).t), atol=1e-5)
    ident = compose_np(a, inverse_np(a))
    np.testing.assert_allclose(ident.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ident.t, 0.0, atol=1e-12)


def _se2_matrix(p):
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0, 0, 1.0]])


def test_se2_compose_inverse_match_homogeneous_matrices():
    a, b = np.array([0.4, -1.2, 2.5]), np.array([-0.3, 0.7, -1.9])
    np.testing.assert_allclose(
        _se2_matrix(se2.compose(a, b)), _se2_matrix(a) @ _se2_matrix(b), atol=1e-12
    )
    np.testing.assert_allclose(
        _se2_matrix(se2.inverse(a)), np.linalg.inv(_se2_matrix(a)), atol=1e-12
    )


def test_se2_integrate_matches_fine_euler_steps():
    pose, twist, dt = np.array([0.2, -0.1, 0.5]), np.array([0.3, 0.05, 1.3]), 0.8
    p = pose.copy()
    n = 20000
    for _ in range(n):  # independent reference: tiny body-frame steps
        c, s = math.cos(p[2]), math.sin(p[2])
        p = p + dt / n * np.array(
            [c * twist[0] - s * twist[1], s * twist[0] + c * twist[1], twist[2]]
        )
    np.testing.assert_allclose(se2.integrate(pose, twist, dt), p, atol=1e-4)
    # ω → 0 is the straight line, finite.
    np.testing.assert_allclose(
        se2.integrate(np.zeros(3), np.array([1.0, 0.5, 1e-12]), 2.0), [2.0, 1.0, 2e-12], atol=1e-9
    )


@pytest.mark.parametrize("a", [-7.0, -math.pi, 0.0, math.pi, 3 * math.pi + 0.1])
def test_wrap_angle_range_and_equivalence(a):
    w = float(se2.wrap_angle(a))
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-12)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-12)


def test_pinhole_round_trip_numpy_and_jax():
    intr = Intrinsics(500.0, 480.0, 319.5, 199.5, 640, 400)
    P = np.array([[0.1, -0.2, 1.0], [-0.3, 0.05, 2.5], [0.0, 0.0, 0.7]])
    uv = project_points(P, intr.fx, intr.fy, intr.cx, intr.cy)
    # Independent reference: K P / z.
    ref = (intr.K @ P.T).T
    np.testing.assert_allclose(uv, ref[:, :2] / ref[:, 2:], atol=1e-9)
    back = back_project_points(uv, P[:, 2], intr.fx, intr.fy, intr.cx, intr.cy)
    np.testing.assert_allclose(back, P, atol=1e-12)
    uvj = project_points(jnp.asarray(P, jnp.float32), *intr.as_array())
    np.testing.assert_allclose(np.asarray(uvj), uv, atol=1e-3)


def test_depth_codec_round_trip_and_no_reading():
    d = np.array([[0.0, np.nan, 1.2344, -1.0], [np.inf, 65.534, 65.6, 0.0004]], np.float32)
    mm = depth_to_mm(d)
    assert mm.dtype == np.uint16
    np.testing.assert_array_equal(mm, [[0, 0, 1234, 0], [0, 65534, 0, 0]])
    back = mm_to_depth(mm)
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, [[0, 0, 1.234, 0], [0, 65.534, 0, 0]], atol=1e-5)
    np.testing.assert_allclose(mm_to_depth(np.array([[10]], np.uint16), 0.0002), [[0.002]])
