"""Keypoint tracks of a serial-chain world at keypoint level (no rendering), with ground truth.

Points are sampled on every link's box surface (in the link frames; ``chain.ChainConfig``) and on
the ground around the pedestal (static, with the base: group 0), moved by the chain's forward
kinematics (``chain.forward_kinematics``, the same link poses as ``ChainWorld.link_poses``) along
a random joint-velocity excitation, and observed with the keypoint-level noise model of
``identify.chains``: depth noise z (1 + σ_rel e) along the ray, lateral pixel noise.

Visibility from self-occlusion: a point is seen when its face looks toward the camera
(back-face test) and no other link box (the pedestal included) crosses the ray from the camera
to it (slab test), and it projects inside the image. Links pass through each other (contacts
are off in the worlds), so a point inside another box is hidden too.

Excitation: commands u_k (n,) are joint velocities (rad/s, m/s, as the world's actuators), each
a random draw held for ``hold`` steps; a joint that would leave its range has its command
flipped for that step, so q_{k+1} = q_k + u_k dt holds exactly (q̇ = u, M = I).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kpservo.geometry.se3 import as_numpy, compose_np, inverse_np
from kpservo.sim.chain import ChainConfig, camera_pose, forward_kinematics


@dataclasses.dataclass(frozen=True)
class ChainTracks:
    """Attributes:
    P: (T, N, 3) observed keypoints, metres, camera frame (NaN where not visible).
    visible: (T, N) bool.
    labels: (N,) int, true link (0 = base and ground, i = link i).
    U: (T−1, n) commands (joint velocities), u_k between frames k and k+1.
    q: (T, n) true joint values (rad / m); q_rel = q − q[0] is what frame-0 relative poses see.
    dt_s: command interval, seconds.
    R, t: (n+1, T, 3, 3), (n+1, T, 3): true pose of link i at frame k relative to frame 0,
        camera frame (p_k = R p_0 + t).
    axes_cam: (n, 3) unit joint axes (+axis of ``chain``'s convention), camera frame, frame 0.
    points_cam: (n, 3) metres, joint positions at frame 0 (on the line for revolute).
    joint_types: (n,) str.
    points_link, normals_link: (N, 3) each point and its surface normal in its link's frame
        (L0 for the base and the ground); box_of: (N,) the box it lies on (−1: the ground).
    """

    P: np.ndarray
    visible: np.ndarray
    labels: np.ndarray
    U: np.ndarray
    q: np.ndarray
    dt_s: float
    R: np.ndarray
    t: np.ndarray
    axes_cam: np.ndarray
    points_cam: np.ndarray
    joint_types: tuple[str, ...]
    points_link: np.ndarray | None = None
    normals_link: np.ndarray | None = None
    box_of: np.ndarray | None = None

    def keypoints(self) -> ChainKeypoints:
        """The tracked points in their link frames, to observe them at other configurations
        (``observe_keypoints``)."""
        return ChainKeypoints(self.points_link, self.normals_link, self.labels, self.box_of)


@dataclasses.dataclass(frozen=True)
class ChainKeypoints:
    """Keypoints fixed on the links: points_link (N, 3) and normals_link (N, 3) in the frame of
    their link (L0 for the pedestal and the ground), labels (N,) the link, box_of (N,) the box
    each point lies on (−1: the ground, on no box)."""

    points_link: np.ndarray
    normals_link: np.ndarray
    labels: np.ndarray
    box_of: np.ndarray


def excitation(config: ChainConfig, rng: np.random.Generator, num_frames: int, hold: int = 3):
    """-> q (T, n), U (T−1, n): random joint velocities, module docstring. Speeds: 0.5 × the
    joint's range per second RMS, from the middle of the range."""
    lo = np.array([r[0] for r in config.joint_ranges])
    hi = np.array([r[1] for r in config.joint_ranges])
    dt, n = config.dt_s, config.num_joints
    q = np.zeros((num_frames, n))
    q[0] = np.clip(0.0, lo, hi) * 0.5 + (lo + hi) / 4  # between 0 and the range centre
    U = np.zeros((num_frames - 1, n))
    u = np.zeros(n)
    for k in range(num_frames - 1):
        if k % hold == 0:
            u = rng.normal(size=n) * 0.5 * (hi - lo)
        nxt = q[k] + u * dt
        u = np.where((nxt < lo) | (nxt > hi), -u, u)
        U[k] = u
        q[k + 1] = q[k] + u * dt
    return q, U


def _boxes(config: ChainConfig):
    """-> centres (n+1, 3), half axes (n+1, 3, 3) columns, in the link frames."""
    out = [config.link_box(i) for i in range(config.num_joints + 1)]
    return np.array([c for c, _ in out]), np.array([a for _, a in out])


def sample_surface(rng, centre, half_axes, count):
    """``count`` points uniform on a box surface -> (points (count, 3), normals (count, 3))."""
    ext = np.linalg.norm(half_axes, axis=0)
    area = np.array([ext[1] * ext[2], ext[0] * ext[2], ext[0] * ext[1]])
    axis = rng.choice(3, count, p=area / area.sum())
    sign = rng.choice([-1.0, 1.0], count)
    uv = rng.uniform(-1, 1, (count, 3))
    uv[np.arange(count), axis] = sign
    pts = centre + uv @ half_axes.T
    normals = half_axes.T[axis] / ext[axis][:, None] * sign[:, None]
    return pts, normals


def _occluded(p, centres, half_axes, own):
    """p (T, N, 3) camera-frame points; boxes per frame centres (T, B, 3), half_axes
    (T, B, 3, 3) camera frame; own (N,) box of each point (−1: none) -> (T, N) bool."""
    inv = half_axes / np.sum(half_axes**2, axis=2, keepdims=True)  # columns / |a|²
    o = -np.einsum("tbij,tbi->tbj", inv, centres)[:, None]  # (T, 1, B, 3) camera origin
    d = np.einsum("tbij,tni->tnbj", inv, p)  # (T, N, B, 3) ray to the point
    with np.errstate(divide="ignore", invalid="ignore"):
        s1, s2 = (-1 - o) / d, (1 - o) / d
    s1 = np.where(np.abs(d) < 1e-12, np.where(np.abs(o) <= 1, -np.inf, np.inf), s1)
    s2 = np.where(np.abs(d) < 1e-12, np.where(np.abs(o) <= 1, np.inf, -np.inf), s2)
    enter = np.max(np.minimum(s1, s2), axis=-1)
    leave = np.min(np.maximum(s1, s2), axis=-1)
    hit = (enter < leave) & (leave > 0) & (enter < 1 - 1e-4)
    hit &= np.arange(centres.shape[1])[None, None] != own[None, :, None]
    return hit.any(-1)


def chain_tracks(
    config: ChainConfig,
    seed: int,
    *,
    num_frames: int = 120,
    points_per_link: int = 80,
    ground_points: int = 120,
    depth_sigma_rel: float = 0.01,
    pixel_sigma: float = 0.5,
    occlusion: bool = True,
    min_seen_frames: int = 10,
) -> ChainTracks:
    """Tracks of one excitation of ``config`` (module docstring); ``seed`` draws the excitation,
    the points and the noise. Base points count among ``points_per_link``. Points seen in fewer
    than ``min_seen_frames`` frames are dropped (a tracker never reports what it never sees)."""
    rng = np.random.default_rng([int(seed), 0x7AC5])
    n = config.num_joints
    q, U = excitation(config, rng, num_frames)
    T_cam_L0 = compose_np(inverse_np(camera_pose(config)), config.base_pose())
    centres, half = _boxes(config)
    X, normals, labels, own = [], [], [], []
    for i in range(n + 1):
        pts, nrm = sample_surface(rng, centres[i], half[i], points_per_link)
        X.append(pts), normals.append(nrm)
        labels.append(np.full(points_per_link, i)), own.append(np.full(points_per_link, i))
    # ground around the pedestal, in L0 (z = 0 is the ground: the pedestal stands on it)
    reach = sum(config.link_lengths_m) * 0.8
    g = np.column_stack([rng.uniform(-reach, reach, (ground_points, 2)), np.zeros(ground_points)])
    X.append(g), normals.append(np.tile([0.0, 0.0, 1.0], (ground_points, 1)))
    labels.append(np.zeros(ground_points, int)), own.append(np.full(ground_points, -1))
    X, normals = np.concatenate(X), np.concatenate(normals)
    labels, own = np.concatenate(labels), np.concatenate(own)
    T = num_frames
    Rl = np.zeros((n + 1, T, 3, 3))
    tl = np.zeros((n + 1, T, 3))
    for k in range(T):
        for i, pose in enumerate(forward_kinematics(config, q[k], T_cam_L0)):
            Rl[i, k], tl[i, k] = as_numpy(pose)
    P_true, visible = _observe(config, Rl, tl, X, normals, labels, own, occlusion)
    intr = config.intrinsics()
    e = rng.normal(size=(T, len(labels), 1))
    P = P_true * (1.0 + depth_sigma_rel * e)
    P[..., :2] += rng.normal(size=(T, len(labels), 2)) * pixel_sigma * P[..., 2:3] / intr.fx
    P = np.where(visible[..., None], P, np.nan)
    keep = visible.sum(0) >= min_seen_frames
    P, visible, labels = P[:, keep], visible[:, keep], labels[keep]
    X, normals, own = X[keep], normals[keep], own[keep]
    # ground truth relative to frame 0: G_i(k) G_i(0)⁻¹
    R = np.einsum("itab,icb->itac", Rl, Rl[:, 0])
    t = tl - np.einsum("itab,ib->ita", R, tl[:, 0])
    axes, points = [], []
    for i in range(1, n + 1):
        axes.append(Rl[i - 1, 0] @ config.axis(i))
        points.append(tl[i, 0])
    return ChainTracks(
        P, visible, labels, U, q, config.dt_s, R, t, np.array(axes), np.array(points),
        tuple(config.joint_types), X, normals, own,
    )  # fmt: skip


def _observe(config, Rl, tl, X, normals, labels, own, occlusion):
    """Link poses Rl (n+1, T, 3, 3), tl (n+1, T, 3) (camera frame) and points X, normals (N, 3)
    in their link frames -> true camera-frame points (T, N, 3), visibility (T, N) (module
    docstring: image bounds, back faces, boxes in the way)."""
    P_true = np.einsum("ntab,nb->tna", Rl[labels], X) + tl[labels].transpose(1, 0, 2)
    n_cam = np.einsum("ntab,nb->tna", Rl[labels], normals)
    intr = config.intrinsics()
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = P_true[..., :2] / P_true[..., 2:3] * [intr.fx, intr.fy] + [intr.cx, intr.cy]
    visible = (P_true[..., 2] > 0) & np.all(
        (uv >= 0) & (uv <= [intr.width - 1, intr.height - 1]), -1
    )
    if occlusion:
        centres, half = _boxes(config)
        visible &= np.sum(n_cam * P_true, axis=-1) < 0  # the face looks toward the camera
        C = np.einsum("itab,ib->tia", Rl, centres) + tl.transpose(1, 0, 2)
        H = np.einsum("itab,ibc->tiac", Rl, half)
        visible &= ~_occluded(P_true, C, H, own)
    return P_true, visible


def observe_keypoints(
    config: ChainConfig,
    link_poses,
    keypoints: ChainKeypoints,
    rng: np.random.Generator | None = None,
    *,
    depth_sigma_rel: float = 0.01,
    pixel_sigma: float = 0.5,
    occlusion: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """One observation of ``keypoints`` with the links at ``link_poses`` ([T_cam_Li], i = 0..n,
    e.g. ``ChainWorld.link_poses()``), through the noise model of ``chain_tracks`` (no noise
    when ``rng`` is None) -> P (N, 3) metres, camera frame (NaN where hidden), visible (N,)."""
    Rl = np.array([as_numpy(T)[0] for T in link_poses])[:, None]
    tl = np.array([as_numpy(T)[1] for T in link_poses])[:, None]
    kp = keypoints
    P, visible = _observe(
        config, Rl, tl, kp.points_link, kp.normals_link, kp.labels, kp.box_of, occlusion
    )
    P, visible = P[0], visible[0]
    if rng is not None:
        N, fx = len(kp.labels), config.intrinsics().fx
        P = P * (1.0 + depth_sigma_rel * rng.normal(size=(N, 1)))
        P[:, :2] += rng.normal(size=(N, 2)) * pixel_sigma * P[:, 2:3] / fx
    return np.where(visible[:, None], P, np.nan), visible
