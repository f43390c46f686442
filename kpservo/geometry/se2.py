"""Planar poses ``(x, y, θ)`` for ground robots (the RVR+ twin and its turn–drive–turn servo).

NumPy float64, one pose per call: these run in the real-time shell, not in jitted batches.
A pose ``(x, y, θ)`` places a body frame B in a world frame W: ``p_W = Rot(θ) p_B + (x, y)``.
"""

from __future__ import annotations

import math

import numpy as np

# A unicycle command, the RVR+'s: u = [v, ω], forward speed (m/s) then yaw rate (rad/s). Linear
# first: the opposite order to the twist [ω; ν] of the configuration space. Every reader and
# writer of such a command indexes it by these names.
CMD_V, CMD_OMEGA = 0, 1


def wrap_angle(a):
    """Angle(s) in radians -> the same in (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, np.float64), 2 * np.pi)


def compose(a, b) -> np.ndarray:
    """``a ∘ b`` for (3,) poses: b expressed in a's frame, then a placed in W."""
    xa, ya, ta = (float(c) for c in a)
    xb, yb, tb = (float(c) for c in b)
    c, s = math.cos(ta), math.sin(ta)
    return np.array([xa + c * xb - s * yb, ya + s * xb + c * yb, ta + tb])


def inverse(a) -> np.ndarray:
    """(3,) pose -> its inverse, so that ``compose(a, inverse(a))`` is the identity."""
    x, y, th = (float(c) for c in a)
    c, s = math.cos(th), math.sin(th)
    return np.array([-(c * x + s * y), s * x - c * y, -th])


def integrate(pose, twist, dt: float) -> np.ndarray:
    """Exact motion under a constant body twist: pose (x, y, θ) in W, twist (v_x, v_y, ω) in B,
    dt seconds -> new pose. The SE(2) exponential (Lynch & Park, Modern Robotics, Sec. 3.3)."""
    x, y, th = (float(c) for c in pose)
    vx, vy, w = (float(c) for c in twist)
    phi = w * dt
    if abs(phi) > 1e-9:
        sa, ca = math.sin(phi) / w, (1.0 - math.cos(phi)) / w
    else:  # Taylor terms: sin(phi)/w -> dt, (1 - cos(phi))/w -> phi dt / 2
        sa, ca = dt * (1 - phi * phi / 6), dt * phi / 2
    dx_b, dy_b = sa * vx - ca * vy, ca * vx + sa * vy
    return compose((x, y, th), (dx_b, dy_b, phi))
