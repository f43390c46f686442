"""Pose refinement under the anisotropic depth noise (kpservo.identify.refine) and the joint fit
over all frames (kpservo.identify.jointfit), on small NumPy scenes with known motion."""

from __future__ import annotations

import numpy as np

from kpservo.identify.jointfit import fit_joint
from kpservo.identify.metrics import axis_angle_error_deg, line_distance
from kpservo.identify.refine import refine_group
from kpservo.identify.synthetic import rodrigues

SIGMA_REL, SIGMA_LAT = 0.01, 0.001


def _observe(rng, X, R, t):
    """Frame-0 points X (N, 3) under poses (T, 3, 3), (T, 3) -> noisy P (T, N, 3): depth noise
    along the ray, lateral noise."""
    P = np.einsum("kab,nb->kna", R, X) + t[:, None]
    P = P * (1 + SIGMA_REL * rng.normal(size=P.shape[:2] + (1,)))
    return P + SIGMA_LAT * rng.normal(size=P.shape)


def _rotation_error_deg(Ra, Rb):
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_refine_group_beats_the_isotropic_fit():
    rng = np.random.default_rng(0)
    T, N = 30, 25
    X = np.array([0.0, 0.0, 1.2]) + rng.uniform(-0.08, 0.08, (N, 3))
    R = np.stack([rodrigues(rng.normal(size=3) * 0.2) for _ in range(T)])
    R[0] = np.eye(3)
    t = rng.normal(size=(T, 3)) * 0.03
    t[0] = 0
    t = t + np.einsum("kab,b->ka", np.eye(3) - R, X.mean(0))  # turn about the body
    P = _observe(rng, X, R, t)
    # start: the poses a little off (as an isotropic Kabsch leaves them), X from frame 0
    # (turned about the body's centroid, which stays where it is)
    R0 = np.stack([rodrigues(rng.normal(size=3) * 0.02) for _ in range(T)]) @ R
    t0 = np.einsum("kab,b->ka", R - R0, X.mean(0)) + t
    Rr, tr, Xr, ok = refine_group(P, np.ones((T, N), bool), R0, t0, P[0], SIGMA_REL, SIGMA_LAT)
    assert ok.all()
    assert np.allclose(Rr[0], np.eye(3)) and np.allclose(tr[0], 0)
    err0 = _rotation_error_deg(R0[1:], R[1:]).mean()
    err = _rotation_error_deg(Rr[1:], R[1:]).mean()
    assert err < 0.4 * err0


def _revolute_scene(rng, T=60, N=30):
    a = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    c = np.array([-0.1, 0.05, 1.1])
    X = c + np.array([0.15, 0.0, 0.0]) + rng.uniform(-0.05, 0.05, (N, 3))
    q = 0.6 * np.sin(np.linspace(0, 3 * np.pi, T))
    R = np.stack([rodrigues(qk * a) for qk in q])
    t = c - R @ c
    return a, c, X, q, _observe(rng, X, R, t)


def test_fit_joint_revolute_from_a_rough_start():
    rng = np.random.default_rng(2)
    a, c, X, q, P = _revolute_scene(rng)
    T = len(q)
    a0 = rodrigues(np.array([0.03, 0.0, 0.02])) @ a  # ~2° off
    c0 = c + np.array([0.01, -0.008, 0.0])
    I3 = np.tile(np.eye(3), (T, 1, 1))
    axis, point, qf, motion = fit_joint(
        "revolute", P, np.ones(P.shape[:2], bool), I3, np.zeros((T, 3)), P[0] * 1.0,
        a0, c0, q + 0.01 * rng.normal(size=T), SIGMA_REL, SIGMA_LAT,
    )  # fmt: skip
    assert motion is not None
    assert axis_angle_error_deg(axis, a) < 0.3 < axis_angle_error_deg(a0, a)
    assert line_distance(point, axis, c, a) < 2e-3
    assert axis @ a0 > 0 and qf[0] == 0
    assert np.max(np.abs(qf - q)) < np.radians(1.0)


def test_fit_joint_prismatic():
    rng = np.random.default_rng(3)
    T, N = 50, 30
    e = np.array([0.6, 0.2, -0.77]) / np.linalg.norm([0.6, 0.2, -0.77])
    X = np.array([0.1, 0.0, 1.0]) + rng.uniform(-0.05, 0.05, (N, 3))
    s = 0.06 * np.sin(np.linspace(0, 2 * np.pi, T))
    P = _observe(rng, X, np.tile(np.eye(3), (T, 1, 1)), s[:, None] * e)
    e0 = rodrigues(np.array([0.0, 0.04, 0.0])) @ e
    axis, point, qf, _ = fit_joint(
        "prismatic", P, np.ones((T, N), bool), np.tile(np.eye(3), (T, 1, 1)), np.zeros((T, 3)),
        P[0] * 1.0, e0, None, s, SIGMA_REL, SIGMA_LAT,
    )  # fmt: skip
    assert point is None
    assert axis_angle_error_deg(axis, e) < 0.5 < axis_angle_error_deg(e0, e)
    assert np.max(np.abs(qf - s)) < 3e-3
