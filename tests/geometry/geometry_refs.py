"""Helpers shared by the geometry tests (float64 NumPy references, random rigid data)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation as SciRot


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return SciRot.random(random_state=rng).as_matrix()


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees, in float64."""
    R = np.asarray(R_a, np.float64).T @ np.asarray(R_b, np.float64)
    return float(np.degrees(np.linalg.norm(SciRot.from_matrix(R).as_rotvec())))


def kabsch_reference(P, Q, w=None, with_scale=False):
    """NumPy float64 Umeyama (SVD with det correction): argmin Σ w‖Q − (s R P + t)‖²."""
    P = np.asarray(P, np.float64)
    Q = np.asarray(Q, np.float64)
    w = np.ones(len(P)) if w is None else np.asarray(w, np.float64)
    w = w / w.sum()
    p_bar, q_bar = w @ P, w @ Q
    Pc, Qc = P - p_bar, Q - q_bar
    H = (Qc * w[:, None]).T @ Pc
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    s = float(np.sum(S * np.diag(D)) / np.sum(w * np.sum(Pc * Pc, axis=1))) if with_scale else 1.0
    return R, q_bar - s * R @ p_bar, s
