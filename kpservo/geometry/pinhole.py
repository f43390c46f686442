"""The pinhole projection, written once for NumPy and JAX callers alike.

OpenCV's camera frame (x right, y down, z forward) and pixel convention (centres at integers):
``u = fx x / z + cx``, ``v = fy y / z + cy`` (Hartley & Zisserman, eq. 6.1). The array module is
taken from the input, so NumPy float64 stays float64 and traced JAX arrays stay in the trace.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _xp(x):
    return jnp if isinstance(x, jax.Array) else np


def project_points(points, fx, fy, cx, cy, z=None):
    """points: (..., 3) camera frame, metres -> (..., 2) pixels (u, v).

    ``z`` replaces the divisor (same shape as ``points[..., 2]``), for callers that guard points
    at or behind the camera with a safe depth; by default the points' own z is used.
    """
    xp = _xp(points)
    zz = points[..., 2] if z is None else z
    return xp.stack([fx * points[..., 0] / zz + cx, fy * points[..., 1] / zz + cy], axis=-1)


def back_project_points(uv, z, fx, fy, cx, cy):
    """uv: (..., 2) pixels, z: (...) metres -> (..., 3) camera-frame points (inverse of
    ``project_points`` at depth z)."""
    xp = _xp(uv)
    return xp.stack([(uv[..., 0] - cx) / fx * z, (uv[..., 1] - cy) / fy * z, z], axis=-1)
