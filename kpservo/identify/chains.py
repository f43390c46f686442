"""Synthetic serial chains seen by one RGB-D camera: 3-D keypoint tracks with known groups.

The reference for segmentation tests and benchmarks (tests/identify/test_segment.py,
scripts/bench_segment.py); NumPy float64, seeded, no JAX.

A chain is a static background (label 0, a plane behind the mechanism) and ``num_links``
links (labels 1..L), link j hung on link j−1 (link 1 on the world) by a revolute joint (axis
through the joint point) or a prismatic one (along a fixed direction of its parent). Every
joint is driven by a sum of sinusoids, zero at frame 0, so frame 0 is the reference and the
pose of link j at frame k is its forward kinematics G_j(k) = G_{j−1}(k) ∘ J_j(q_j(k)) with
every joint expressed in the frame-0 camera frame. Camera frame as everywhere: OpenCV, z ahead.

The observation follows the keypoint-level model (kpservo.sim.observe): depth noise
z (1 + σ_rel e) along the ray, a small lateral pixel noise, gross outliers (a keypoint that
jumped 5–30 cm) and occlusion (random drop-outs, and tracks seen only in a short window).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kpservo.identify.synthetic import random_unit, rodrigues


@dataclass(frozen=True)
class ChainSequence:
    """Attributes:
    P: (T, N, 3) observed keypoints, metres, camera frame (NaN where not visible).
    visible: (T, N) bool.
    labels: (N,) int, true group (0 = static background, j = link j).
    R: (G, T, 3, 3), t: (G, T, 3): true pose of group g at frame k relative to frame 0
        (p_k = R p_0 + t); group 0 is the identity.
    joint_types: (L,) str, "revolute" or "prismatic".
    outlier: (T, N) bool, the observations replaced by a gross outlier.
    """

    P: np.ndarray
    visible: np.ndarray
    labels: np.ndarray
    R: np.ndarray
    t: np.ndarray
    joint_types: tuple[str, ...]
    outlier: np.ndarray


def _excitation(rng: np.random.Generator, T: int, amplitude: float) -> np.ndarray:
    """(T,) a smooth random joint trajectory, q(0) = 0, |q| ≤ amplitude."""
    s = np.linspace(0.0, 1.0, T)
    q = np.zeros(T)
    for _ in range(3):
        f = rng.uniform(0.5, 3.0)
        phase = rng.uniform(0, 2 * np.pi)
        q += np.sin(2 * np.pi * f * s + phase) - np.sin(phase)
    return amplitude * q / max(np.abs(q).max(), 1e-9)


def make_chain(
    rng: np.random.Generator,
    *,
    num_links: int = 3,
    num_frames: int = 120,
    num_points: int = 300,
    background_fraction: float = 0.25,
    depth_sigma_rel: float = 0.02,
    pixel_sigma: float = 0.5,
    focal_px: float = 600.0,
    outlier_rate: float = 0.05,
    dropout_rate: float = 0.05,
    short_track_fraction: float = 0.1,
    prismatic_probability: float = 0.3,
) -> ChainSequence:
    """A random chain and its observed tracks (module docstring).

    rng: seeded generator (same seed, same chain). Links are 0.2–0.3 m boxes (0.08 × 0.04 m
    section) starting about 1 m in front of the camera; revolute joints swing 35–70°,
    prismatic ones slide 8–15 cm. ``background_fraction`` of the points lie on a plane 1.5 m
    away; the rest are spread evenly over the links. ``short_track_fraction`` of the points are
    seen only in one window of 10–40 % of the frames (half of them from frame 0 on).
    """
    T, N, L = num_frames, num_points, num_links
    n_bg = int(round(background_fraction * N))
    per_link = np.full(L, (N - n_bg) // L)
    per_link[: (N - n_bg) - per_link.sum()] += 1
    labels = np.concatenate(
        [np.zeros(n_bg, int)] + [np.full(c, j + 1) for j, c in enumerate(per_link)]
    )

    # Frame-0 geometry: the links as boxes laid end to end, roughly across the image.
    start = np.array([rng.uniform(-0.35, -0.25), rng.uniform(-0.1, 0.1), rng.uniform(0.9, 1.1)])
    X0 = np.zeros((N, 3))
    X0[:n_bg] = np.column_stack(
        [
            rng.uniform(-0.6, 0.6, n_bg),
            rng.uniform(-0.45, 0.45, n_bg),
            rng.uniform(1.45, 1.55, n_bg),
        ]
    )
    joints, axes, types = [], [], []
    heading = rng.uniform(-0.4, 0.4)
    for j in range(L):
        length = rng.uniform(0.2, 0.3)
        d = np.array([np.cos(heading), np.sin(heading), rng.uniform(-0.2, 0.2)])
        d /= np.linalg.norm(d)
        side = np.cross(d, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        up = np.cross(d, side)
        m = labels == j + 1
        a, b, c = (
            rng.uniform(0.02, length, m.sum()),
            rng.uniform(-0.04, 0.04, m.sum()),
            rng.uniform(-0.02, 0.02, m.sum()),
        )
        X0[m] = start + a[:, None] * d + b[:, None] * side + c[:, None] * up
        kind = "prismatic" if rng.uniform() < prismatic_probability else "revolute"
        if kind == "revolute":
            axis = random_unit(rng)
            axis -= 0.7 * (axis @ d) * d  # mostly across the link: a swing, not a spin
            axis /= np.linalg.norm(axis)
        else:
            axis = d if rng.uniform() < 0.5 else random_unit(rng)
        joints.append(start.copy())
        axes.append(axis)
        types.append(kind)
        start = start + length * d
        heading += rng.uniform(-0.8, 0.8)

    # Forward kinematics: G_j(k) = G_{j−1}(k) ∘ J_j(q_j(k)), all in the frame-0 camera frame.
    G = len(types) + 1
    R = np.tile(np.eye(3), (G, T, 1, 1))
    t = np.zeros((G, T, 3))
    for j, (c, a, kind) in enumerate(zip(joints, axes, types, strict=True)):
        amp = np.deg2rad(rng.uniform(35, 70)) if kind == "revolute" else rng.uniform(0.08, 0.15)
        q = _excitation(rng, T, amp)
        for k in range(T):
            if kind == "revolute":  # x ↦ Rj (x − c) + c
                Rj = rodrigues(q[k] * a)
                tj = c - Rj @ c
            else:
                Rj, tj = np.eye(3), q[k] * a
            R[j + 1, k] = R[j, k] @ Rj
            t[j + 1, k] = R[j, k] @ tj + t[j, k]

    P_true = np.einsum("ntab,nb->tna", R[labels], X0) + t[labels].transpose(1, 0, 2)

    # Depth noise along the ray (z (1 + σ e) scales the whole point), lateral pixel noise.
    e = rng.normal(size=(T, N, 1))
    P = P_true * (1.0 + depth_sigma_rel * e)
    lateral = rng.normal(size=(T, N, 2)) * pixel_sigma * P[..., 2:3] / focal_px
    P[..., :2] += lateral
    outlier = rng.uniform(size=(T, N)) < outlier_rate
    jump = np.stack([random_unit(rng) for _ in range(T * N)]).reshape(T, N, 3)
    P = np.where(outlier[..., None], P + jump * rng.uniform(0.05, 0.3, (T, N, 1)), P)

    visible = rng.uniform(size=(T, N)) >= dropout_rate
    visible[0] = True
    short = rng.choice(N, int(round(short_track_fraction * N)), replace=False)
    for n, i in enumerate(short):
        w = int(rng.uniform(0.1, 0.4) * T)
        s = 0 if n % 2 == 0 else rng.integers(1, T - w)
        visible[:, i] = False
        visible[s : s + w, i] = True
    P = np.where(visible[..., None], P, np.nan)
    return ChainSequence(P, visible, labels, R, t, tuple(types), outlier & visible)
