"""SO(3): hat, vee, exp, log for one rotation at a time (vmap at the call site).

Rotations are 3×3 float matrices; axis-angle vectors are ``r = θ ω`` with ``‖ω‖ = 1``,
``θ ∈ [0, π]``.

Why hand-written: ``jax.scipy.spatial.transform.Rotation`` is accurate near π but its
``as_rotvec``/``from_rotvec`` have NaN gradients at the identity (the norm of a zero vector),
and jaxlie goes through quaternions (an extra conversion and its own π handling). These
functions are branch-free (``jnp.where`` with safe inputs on the unused side) so values *and*
gradients stay finite at θ = 0 and near/at θ = π in float32. See docs/architecture.md for the
comparison the tests make against both.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.geometry import smallmat

# Below this θ², exp/log use Taylor series: float32 has ~7 digits, so sin θ/θ etc. lose all
# precision to cancellation well before θ² = 1e-6.
_SMALL_THETA_SQ = 1e-6
# For cos θ below this, log takes the axis from the symmetric part of R (well conditioned,
# 1 − cos θ ≥ 1.5) instead of the skew part (whose conditioning goes like 1/sin θ → ∞ at π).
_NEAR_PI_COS = -0.5


def _mm(a, b):
    # 3×3 products as multiply-adds: exact float32 (a GPU dot would default to TF32, ~1e-3
    # relative, ~1 mm at 1 m) and fused into the caller instead of a batched GEMM under vmap.
    return smallmat.matmul(a, b)


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


def hat(omega: jnp.ndarray) -> jnp.ndarray:
    """Skew-symmetric matrix of a 3-vector: ``hat(a) @ b == cross(a, b)``.

    omega: (3,) -> (3, 3)
    """
    assert omega.shape == (3,), omega.shape
    x, y, z = omega[0], omega[1], omega[2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y]),
            jnp.stack([z, zero, -x]),
            jnp.stack([-y, x, zero]),
        ]
    )


def vee(W: jnp.ndarray) -> jnp.ndarray:
    """Inverse of ``hat`` (reads the skew part; the symmetric part is ignored).

    W: (3, 3) -> (3,)
    """
    assert W.shape == (3, 3), W.shape
    return 0.5 * jnp.stack([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


def exp(omega: jnp.ndarray) -> jnp.ndarray:
    """Rodrigues' formula, R = I + A [ω]× + B [ω]×², A = sin θ/θ, B = (1 − cos θ)/θ².

    omega: (3,) axis-angle, radians -> (3, 3) rotation matrix.
    (Lynch & Park, Modern Robotics, eq. 3.51.)
    """
    assert omega.shape == (3,), omega.shape
    theta_sq = _dot(omega, omega)
    small = theta_sq < _SMALL_THETA_SQ
    # Shim: sqrt'(0) is inf, so feed the unused branch a safe θ² = 1.
    theta_sq_safe = jnp.where(small, jnp.ones_like(theta_sq), theta_sq)
    theta = jnp.sqrt(theta_sq_safe)
    a = jnp.where(small, 1.0 - theta_sq / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta_sq / 24.0, (1.0 - jnp.cos(theta)) / theta_sq_safe)
    K = hat(omega)
    return jnp.eye(3, dtype=omega.dtype) + a * K + b * _mm(K, K)


def log(R: jnp.ndarray) -> jnp.ndarray:
    """Axis-angle vector of a rotation matrix, θ ∈ [0, π].

    R: (3, 3) -> (3,) radians. Finite values and gradients at θ = 0, near and at θ = π.
    Generic branch: r = θ/(2 sin θ) vee(R − Rᵀ). Near π: (R + Rᵀ)/2 = cos θ I + (1 − cos θ) ωωᵀ,
    so ω is the largest column of that matrix, normalised, signed by the skew part.
    """
    assert R.shape == (3, 3), R.shape
    skew = vee(R)  # = sin θ · ω
    cos = jnp.clip(0.5 * (jnp.trace(R) - 1.0), -1.0, 1.0)
    sin_sq = _dot(skew, skew)
    small = (sin_sq < _SMALL_THETA_SQ) & (cos > 0.0)
    near_pi = cos < _NEAR_PI_COS

    sin_safe = jnp.sqrt(jnp.where(small | (sin_sq <= 0.0), jnp.ones_like(sin_sq), sin_sq))
    theta = jnp.arctan2(sin_safe, cos)
    theta = jnp.where(small, jnp.zeros_like(theta), theta)
    # θ/sin θ ≈ 1 + θ²/6 ≈ 1 + sin²θ/6 for small θ.
    generic = jnp.where(small, 1.0 + sin_sq / 6.0, theta / sin_safe) * skew

    # Near-π branch; safe denominators where it is unused.
    one_minus_cos = jnp.where(near_pi, 1.0 - cos, jnp.ones_like(cos))
    sym = 0.5 * (R + R.T) - cos * jnp.eye(3, dtype=R.dtype)
    outer = sym / one_minus_cos  # ≈ ωωᵀ
    j = jnp.argmax(jnp.diagonal(outer))
    col = outer[:, j]
    diag_safe = jnp.where(near_pi, jnp.maximum(outer[j, j], 1e-12), jnp.ones_like(cos))
    axis = col / jnp.sqrt(diag_safe)
    sign = jnp.where(_dot(axis, skew) < 0.0, -1.0, 1.0)
    # θ from the symmetric branch: π − asin(sin θ) is better conditioned than acos near −1.
    # Shim as in exp: sqrt'(0) is inf, so exactly at π (sin θ = 0) the root gets a safe input.
    sin_sq_pi = jnp.where(near_pi, sin_sq, 0.25)
    has_sin = sin_sq_pi > 0.0
    sin_pi = jnp.where(has_sin, jnp.sqrt(jnp.where(has_sin, sin_sq_pi, 1.0)), 0.0)
    theta_pi = jnp.pi - jnp.arcsin(jnp.minimum(sin_pi, 1.0))
    pi_branch = sign * theta_pi * axis

    return jnp.where(near_pi, pi_branch, generic)


def angle(R: jnp.ndarray) -> jnp.ndarray:
    """Rotation angle θ ∈ [0, π] of R (radians), robust at both ends. R: (3, 3) -> ().

    The gradient at the identity is taken as 0 (the norm is not differentiable there).
    """
    r = log(R)
    n2 = _dot(r, r)
    positive = n2 > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, n2, 1.0)), 0.0)


def geodesic_distance(R_a: jnp.ndarray, R_b: jnp.ndarray) -> jnp.ndarray:
    """Angle of R_aᵀ R_b in radians. R_a, R_b: (3, 3) -> ()."""
    return angle(_mm(R_a.T, R_b))


# --------------------------------------------------------------------------------------------
# Elementary rotations for NumPy and JAX callers (sims, twins, plots): the array module is taken
# from the input, so a Python or NumPy angle gives a float64 NumPy matrix (math.sin/cos, as the
# sims always used) and a JAX angle stays in the trace.
# --------------------------------------------------------------------------------------------


def _is_jax(x) -> bool:
    return isinstance(x, jax.Array)


def rot_x(theta):
    """Rotation about x by ``theta`` radians: () -> (3, 3)."""
    if _is_jax(theta):
        c, s = jnp.cos(theta), jnp.sin(theta)
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(theta):
    """Rotation about z by ``theta`` radians: () -> (3, 3)."""
    if _is_jax(theta):
        c, s = jnp.cos(theta), jnp.sin(theta)
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle_matrix(axis, angle):
    """Rotation by ``angle`` radians about the UNIT vector ``axis`` (3,) -> (3, 3).

    Rodrigues' formula R = I + sin θ [k]× + (1 − cos θ) [k]×² (Lynch & Park, eq. 3.51), for
    constructing known rotations; ``exp`` is the guarded map for estimated axis-angles.
    """
    if _is_jax(axis) or _is_jax(angle):
        k = jnp.asarray(axis)
        K = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        return jnp.eye(3) + jnp.sin(angle) * K + (1 - jnp.cos(angle)) * (K @ K)
    k = np.asarray(axis, float)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def log_np(R):
    """Axis-angle of rotation matrices in NumPy float64 (θ ∈ [0, π]): R (..., 3, 3) -> (..., 3).

    For the shell's float64 analysis (twin tables, plans); ``log`` is the jitted float32 path.
    SciPy's conversion, which is accurate near π in float64, wrapped here so that no other
    module needs its own rotation library.
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-1])
