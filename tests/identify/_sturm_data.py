"""Synthetic relative-pose trajectories with a known joint (NumPy float64, seeded)."""

from __future__ import annotations

import numpy as np

from kpservo.identify.synthetic import random_rotation, random_unit, rodrigues


def relative_trajectory(kind, rng, *, T=120, radius=0.2, amp=1.0, sp=0.003, so=0.01, outl=0.05):
    """(R (T, 3, 3), t (T, 3), axis (3,), point on the axis (3,)) of a child relative to its
    parent: q = amp sin(2π 1.3 s); position noise sp (m), orientation noise so (rad) and a
    share ``outl`` of frames replaced by random poses."""
    a = random_unit(rng)
    c = rng.normal(size=3) * 0.2
    R0 = random_rotation(rng)
    off = np.cross(a, random_unit(rng))
    t0 = c + off / np.linalg.norm(off) * radius
    q = amp * np.sin(2 * np.pi * 1.3 * np.linspace(0, 1, T))
    R, t = np.empty((T, 3, 3)), np.empty((T, 3))
    for k in range(T):
        if kind == "revolute":
            A = rodrigues(q[k] * a)
            R[k], t[k] = A @ R0, c + A @ (t0 - c)
        elif kind == "prismatic":
            R[k], t[k] = R0, t0 + q[k] * a
        else:
            R[k], t[k] = R0, t0
        R[k] = rodrigues(rng.normal(scale=so, size=3)) @ R[k]
        t[k] += rng.normal(scale=sp, size=3)
        if rng.random() < outl:
            R[k], t[k] = random_rotation(rng), t[k] + 0.2 * random_unit(rng)
    return R, t, a, c
