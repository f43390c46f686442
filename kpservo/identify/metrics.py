"""Joint-estimation metrics in the style of PARIS (Liu et al., ICCV 2023): axis direction
error ignoring the sign, and the distance between two 3-D lines (for revolute axes).
NumPy float64."""

from __future__ import annotations

import numpy as np


def axis_angle_error_deg(axis_a: np.ndarray, axis_b: np.ndarray) -> float:
    """Angle between two axis directions (3,) (any length > 0), sign ignored:
    acos(|a · b| / (|a| |b|)) in degrees, in [0, 90]."""
    a, b = np.asarray(axis_a, float), np.asarray(axis_b, float)
    if a.shape != (3,) or b.shape != (3,):
        raise ValueError(f"axes must be (3,) vectors, got {a.shape} and {b.shape}")
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if not (na > 0 and nb > 0):
        raise ValueError("axes must be non-zero")
    return float(np.degrees(np.arccos(np.clip(abs(a @ b) / (na * nb), 0.0, 1.0))))


def line_distance(
    point_a: np.ndarray,
    dir_a: np.ndarray,
    point_b: np.ndarray,
    dir_b: np.ndarray,
    parallel_tol: float = 1e-9,
) -> float:
    """Shortest distance (metres) between the infinite lines point_a + s dir_a and
    point_b + s dir_b (all (3,)).

    Skew or intersecting lines: |(p_b − p_a) · n| / |n| with n = d_a × d_b. Parallel lines
    (|sin angle| < ``parallel_tol``): |(p_b − p_a) × d_a| / |d_a|. The distance between lines
    is discontinuous at parallel (a tiny tilt in their common plane makes them meet), as in
    PARIS's axis-position metric; the tolerance decides which side a near-parallel pair is on.
    """
    pa, da, pb, db = (np.asarray(x, float) for x in (point_a, dir_a, point_b, dir_b))
    for name, x in (("point_a", pa), ("dir_a", da), ("point_b", pb), ("dir_b", db)):
        if x.shape != (3,):
            raise ValueError(f"{name} must be a (3,) vector, got {x.shape}")
    na, nb = np.linalg.norm(da), np.linalg.norm(db)
    if not (na > 0 and nb > 0):
        raise ValueError("line directions must be non-zero")
    w = pb - pa
    n = np.cross(da, db)
    if np.linalg.norm(n) < parallel_tol * na * nb:
        return float(np.linalg.norm(np.cross(w, da)) / na)
    return float(abs(w @ n) / np.linalg.norm(n))
