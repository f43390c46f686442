"""Synthetic pose sequences with known planes, pivots and input maps (NumPy float64, seeded).

References for the identification tests and figures (tests/identify, scripts/report_identify.py).

A "mechanism" is a rigid body whose material point ``c0`` (the pivot, camera frame at the
reference pose) is driven by translation actuators along fixed camera-frame directions and
which turns about that same body-fixed point under rotation actuators (an XY(Z) stage with a
rotary stage on top: the paper's T-shape; a robot turning in place). With inputs
``u = [u_t; u_r]`` held over dt:

    c_{k+1} = c_k + dt · A_t u_t          (A_t: (3, m_t), m/s per unit input)
    R_{k+1} = exp(dt · A_r u_r) R_k        (A_r: (3, m_r), rad/s per unit input, spatial)

and the relative pose (reference = frame 0) is ``R_k``, ``t_k = c_k − R_k c0``. The pivot
displacement ``c_k − c0`` is then exactly linear in the inputs, and so is ``log R_k`` when all
rotation axes are parallel (planar). Pose noise is a small rigid motion about the keypoint
centroid (what Kabsch–Umeyama's error looks like: t and R errors are correlated through the
centroid), or independent t / R noise with ``noise_about="origin"``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kpservo.geometry import so3


def rodrigues(r: np.ndarray) -> np.ndarray:
    """(3,) axis-angle -> (3, 3) rotation (float64)."""
    theta = float(np.linalg.norm(r))
    return np.eye(3) if theta < 1e-12 else so3.axis_angle_matrix(r / theta, theta)


def random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(R))
    return Q if np.linalg.det(Q) > 0 else -Q


def plane_basis(n: np.ndarray) -> np.ndarray:
    """(3,) unit normal -> (3, 2) orthonormal in-plane basis."""
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)], axis=1)


@dataclass
class Sequence:
    R: np.ndarray  # (T+1, 3, 3)
    t: np.ndarray  # (T+1, 3) metres
    u: np.ndarray  # (T, m)
    A_t: np.ndarray  # (3, m_t)
    A_r: np.ndarray  # (3, m_r)
    c0: np.ndarray  # (3,) pivot, metres
    centroid: np.ndarray  # (3,) reference keypoint centroid, metres
    dt: float


def simulate(
    rng: np.random.Generator,
    A_t: np.ndarray,
    A_r: np.ndarray,
    *,
    T: int = 120,
    dt: float = 0.1,
    c0: np.ndarray | None = None,
    centroid_offset: float = 0.03,
    u: np.ndarray | None = None,
    noise_t: float = 0.0,
    noise_r: float = 0.0,
    noise_about: str = "centroid",
) -> Sequence:
    """Drive the mechanism with i.i.d. N(0, 1) inputs (or ``u`` (T, m)); T+1 poses."""
    A_t = np.asarray(A_t, float).reshape(3, -1)
    A_r = np.asarray(A_r, float).reshape(3, -1)
    m_t, m_r = A_t.shape[1], A_r.shape[1]
    if c0 is None:
        c0 = np.array([0.25, -0.15, 1.0]) + rng.normal(scale=0.05, size=3)
    centroid = c0 + centroid_offset * random_unit(rng)
    if u is None:
        u = rng.normal(size=(T, m_t + m_r))
    c, R = c0.copy(), np.eye(3)
    Rs, ts = [], []
    for k in range(T + 1):
        Rs.append(R)
        ts.append(c - R @ c0)
        if k < T:
            c = c + dt * A_t @ u[k, :m_t]
            R = rodrigues(dt * A_r @ u[k, m_t:]) @ R
    Rs, ts = np.array(Rs), np.array(ts)
    if noise_t > 0 or noise_r > 0:
        for k in range(T + 1):
            Rn = rodrigues(rng.normal(scale=noise_r, size=3))
            dn = rng.normal(scale=noise_t, size=3)
            if noise_about == "centroid":
                b = Rs[k] @ centroid + ts[k]
                ts[k] = Rn @ (ts[k] - b) + b + dn
            else:
                ts[k] = ts[k] + dn
            Rs[k] = Rn @ Rs[k]
    return Sequence(Rs, ts, u, A_t, A_r, c0, centroid, dt)


def planar(rng, *, v=0.1, w=0.5, **kw) -> tuple[Sequence, np.ndarray]:
    """3-DoF planar motion (2 translations + rotation about the normal) in a random plane.

    Returns the sequence and the plane normal. Actuator directions are a random, non-orthogonal
    in-plane mix (so M is not diagonal in the PCA axes)."""
    n = random_unit(rng)
    E = plane_basis(n)
    mix = np.array([[1.0, 0.3], [-0.2, 0.8]]) @ np.linalg.qr(rng.normal(size=(2, 2)))[0]
    return simulate(rng, v * E @ mix, w * n, **kw), n


def turn_in_place(rng, *, w=0.5, **kw) -> Sequence:
    n = random_unit(rng)
    return simulate(rng, np.zeros((3, 0)), w * n, **kw)


def straight_line(rng, *, v=0.1, **kw) -> Sequence:
    return simulate(rng, v * random_unit(rng), np.zeros((3, 0)), **kw)


def gantry(rng, *, v=0.1, **kw) -> Sequence:
    return simulate(rng, v * random_rotation(rng), np.zeros((3, 0)), **kw)


def six_dof(rng, *, v=0.1, w=0.3, **kw) -> Sequence:
    return simulate(rng, v * random_rotation(rng), w * random_rotation(rng), **kw)


def still(rng, *, T=60, **kw) -> Sequence:
    return simulate(rng, np.zeros((3, 0)), np.zeros((3, 0)), T=T, **kw)
