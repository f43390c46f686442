"""Serial-chain worlds: a fixed base, 2–4 revolute/prismatic joints, one RGB-D camera.

Worlds ``arm_rrr`` (the first three joints of a small industrial arm: a vertical waist, then
shoulder and elbow about parallel horizontal axes), ``arm_rpr`` (waist, a horizontal
telescoping boom, a wrist pitch) and ``random_chain(seed)`` (2–4 joints of either type, random
axes, directions and lengths, always in view). Every link is a textured box; links occlude
one another and the base as the chain moves.

Frames (right-handed, metres, radians):

- ``W`` (MuJoCo's world): the ground plane z_W = 0 (a textured background quad), z up.
- ``L0`` (the base, link 0): a fixed pedestal box standing on the ground at ``base_xy_m``,
  turned by ``base_yaw_deg`` about z_W; its top centre is joint 1.
- ``Li`` (link i, i = 1..n): origin on joint i, axes those of L(i−1) at q_i = 0 (every body
  frame is parallel to its parent's at q = 0). The link's box runs from the joint along
  ``link_dirs[i−1]`` (in Li) for ``link_lengths_m[i−1]``; joint i+1 sits at its end.
- ``cam``: OpenCV (x right, y down, z forward); the camera looks at the centre of the chain's
  workspace from ``camera_distance_m``, tilted from the vertical by ``tilt_deg`` toward
  ``azimuth_deg`` and turned by ``yaw_deg`` about its axis (drawn from ``seed`` where None).

Joint convention (sign stated once, used everywhere): ``joint_axes[i−1]`` is a direction in
L(i−1), normalised on use. A revolute joint value q_i is the right-handed rotation of Li about
+axis (T_{L(i−1) Li} = (Rot(axis, q_i), p_i)); a prismatic value is the displacement of Li
along +axis (T = (I, p_i + q_i axis)), with p_i = the joint's position in L(i−1).

Actuation: one MuJoCo ``velocity`` actuator per joint (kv (u − q̇)). A command u (n,) (rad/s
or m/s) is the joint velocity; in the default ``velocity_mode="kinematic"`` qvel is set to u
at every physics substep (a stiff servo), and joint armature (``armature``, the reflected
rotor inertia of a geared servo) dominates the link inertias, so the coupling through the
mass matrix moves q by a negligible amount: q advances by u dt (tests/sim/test_chain.py
bounds the error), stopping at the joint limits. Gravity and contacts are off (links may
pass through each other; the worlds check only that the chain stays in view and above the
ground over its joint ranges).

The world itself (MuJoCo, rendering, ground truth) is ``kpservo.sim.chain_world.ChainWorld``;
this module is the configuration, the kinematics and the view check, in NumPy.

Depth: the OAK-D-like stereo model of ``sim.render.DepthNoise`` with the defaults of
conf/world/tshape_oakd.yaml. Pinhole camera only (no lens model).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from kpservo.geometry import so3
from kpservo.geometry.pinhole import project_points
from kpservo.geometry.se3 import Pose, as_numpy, compose_np
from kpservo.rgbd import Intrinsics
from kpservo.sim import chain_mjcf
from kpservo.sim import render as _render
from kpservo.sim.camera import camera_pose_in_plane, intrinsics_from_fovy

JOINT_TYPES = ("revolute", "prismatic")
Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class ChainConfig:
    """Parameters of one chain world (defaults: ``arm_rrr``). Frozen; build variants with
    ``dataclasses.replace``. Per-joint tuples have one entry per joint, in chain order."""

    name: str = "arm_rrr"  # MJCF model name
    seed: int = 0  # seeds camera angles left as None, textures and depth noise
    # --- kinematics (module docstring for frames and signs) ---------------------------------
    joint_types: tuple[str, ...] = ("revolute", "revolute", "revolute")
    joint_axes: tuple[Vec3, ...] = ((0, 0, 1), (0, 1, 0), (0, 1, 0))  # in the parent link
    link_dirs: tuple[Vec3, ...] = ((0, 0, 1), (1, 0, 0), (1, 0, 0))  # in the link's own frame
    link_lengths_m: tuple[float, ...] = (0.18, 0.26, 0.20)  # joint i to joint i+1 (or tip)
    link_widths_m: tuple[float, ...] = (0.08, 0.07, 0.06)  # square box section
    joint_ranges: tuple[tuple[float, float], ...] = ((-1.0, 1.0), (-1.3, 0.2), (-1.3, 1.0))
    base_size_m: Vec3 = (0.14, 0.14, 0.10)  # pedestal x, y, height (joint 1 on its top)
    base_xy_m: tuple[float, float] = (0.0, 0.0)  # pedestal centre on the ground, W
    base_yaw_deg: float = 0.0  # pedestal rotation about z_W
    link_mass_kg: float = 0.3  # every link (inertia of a uniform box)
    # --- actuation ------------------------------------------------------------------------------
    dt_s: float = 0.1  # control interval, seconds
    substeps: int = 10  # physics steps per control interval
    velocity_mode: str = "kinematic"  # "kinematic" (qvel := u every substep) or "actuator"
    kv: float = 20.0  # velocity-actuator gain, N s/m or N m s/rad
    armature: float = 1.0  # reflected servo inertia per joint, kg m² or kg
    # --- camera ---------------------------------------------------------------------------------
    width: int = 640  # pixels
    height: int = 400  # pixels
    fovy_deg: float = 45.0  # vertical field of view
    camera_distance_m: float = 1.2  # from the workspace centre (the factories fit it)
    tilt_deg: float | None = 35.0  # from the vertical (None: drawn in the tilt range)
    min_tilt_deg: float = 20.0  # range of a drawn tilt
    max_tilt_deg: float = 45.0
    azimuth_deg: float | None = None  # direction the camera leans toward (None: drawn)
    yaw_deg: float | None = None  # roll about the optical axis (None: drawn in ±30)
    near_m: float = 0.05  # clip planes, metres
    far_m: float = 25.0
    view_margin_px: float = 4.0  # every link corner stays this far inside the image
    view_samples: int = 400  # random joint configurations the view check visits
    antialias_samples: int = 4  # MSAA of the RGB image (the link-id render has none)
    # --- appearance -----------------------------------------------------------------------------
    texel_m: float = 0.0005  # link textures: metres per texel
    background_texture_px: int = 1024
    background_tile_m: float = 2.0
    background_size_m: float = 30.0  # side of the ground quad (fills oblique views)
    # --- depth sensor (OAK-D-like stereo; sim.render.DepthNoise) --------------------------------
    depth_noise_kind: str = "stereo"
    depth_sigma_rel: float = 0.02  # iid/correlated kinds only
    depth_corr_px: float = 6.0
    depth_hole_rate: float = 0.05
    depth_disparity_sigma_px: float = 0.1
    depth_baseline_m: float = 0.075
    depth_static_fraction: float = 0.7
    depth_scale_bias: float = 0.005
    depth_flying_px: int = 3

    def __post_init__(self) -> None:
        def bad(name, value, why):
            raise ValueError(f"ChainConfig.{name}={value!r}: {why}")

        n = len(self.joint_types)
        if not 1 <= n <= 6:
            bad("joint_types", self.joint_types, "needs 1 to 6 joints")
        for k, t in enumerate(self.joint_types):
            if t not in JOINT_TYPES:
                bad(f"joint_types[{k}]", t, f"must be one of {JOINT_TYPES}")
        for name in ("joint_axes", "link_dirs", "link_lengths_m", "link_widths_m", "joint_ranges"):
            if len(getattr(self, name)) != n:
                bad(name, getattr(self, name), f"needs one entry per joint ({n})")
        for name in ("joint_axes", "link_dirs"):
            for k, v in enumerate(getattr(self, name)):
                a = np.asarray(v, float)
                if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-6:
                    bad(f"{name}[{k}]", v, "must be a finite non-zero 3-vector")
        for name in ("link_lengths_m", "link_widths_m"):
            for k, v in enumerate(getattr(self, name)):
                if not (math.isfinite(v) and v > 0):
                    bad(f"{name}[{k}]", v, "must be positive")
        for k, (rng, t) in enumerate(zip(self.joint_ranges, self.joint_types, strict=True)):
            if len(rng) != 2 or not rng[0] < rng[1]:
                bad(f"joint_ranges[{k}]", rng, "needs (lo, hi) with lo < hi")
            if t == "revolute" and not (-math.pi < rng[0] and rng[1] < math.pi):
                bad(f"joint_ranges[{k}]", rng, "a revolute range must lie inside (−π, π) rad")
        if len(self.base_size_m) != 3 or min(self.base_size_m) <= 0:
            bad("base_size_m", self.base_size_m, "needs three positive lengths")
        if not (self.dt_s > 0 and self.substeps >= 1):
            bad("dt_s/substeps", (self.dt_s, self.substeps), "need dt_s > 0, substeps >= 1")
        if self.velocity_mode not in ("kinematic", "actuator"):
            bad("velocity_mode", self.velocity_mode, "must be 'kinematic' or 'actuator'")
        for name in ("kv", "armature", "link_mass_kg", "texel_m"):
            if not getattr(self, name) > 0:
                bad(name, getattr(self, name), "must be positive")
        if self.width <= 0 or self.height <= 0:
            bad("width/height", (self.width, self.height), "image size must be positive")
        if not 0 < self.fovy_deg < 180:
            bad("fovy_deg", self.fovy_deg, "must lie in (0, 180) degrees")
        if not 0 < self.near_m < self.far_m:
            bad("near_m/far_m", (self.near_m, self.far_m), "need 0 < near < far")
        if not self.camera_distance_m > self.near_m:
            bad("camera_distance_m", self.camera_distance_m, "must exceed near_m")
        if not 0 <= self.min_tilt_deg <= self.max_tilt_deg < 80:
            bad("min_tilt_deg/max_tilt_deg", (self.min_tilt_deg, self.max_tilt_deg),
                "need 0 <= min <= max < 80")  # fmt: skip
        if self.tilt_deg is not None and not 0 <= self.tilt_deg < 80:
            bad("tilt_deg", self.tilt_deg, "must lie in [0, 80)")
        if self.view_samples < 1:
            bad("view_samples", self.view_samples, "must be >= 1")
        try:
            self.depth_noise()
        except ValueError as e:
            bad("depth_*", self.depth_noise_kind, str(e))

    # ---- derived quantities (NumPy float64) ---------------------------------------------------

    @property
    def num_joints(self) -> int:
        return len(self.joint_types)

    def axis(self, i: int) -> np.ndarray:
        """(3,) unit axis of joint i (1-based) in link i−1's frame."""
        a = np.asarray(self.joint_axes[i - 1], float)
        return a / np.linalg.norm(a)

    def link_dir(self, i: int) -> np.ndarray:
        """(3,) unit direction of link i (1-based) in its own frame."""
        d = np.asarray(self.link_dirs[i - 1], float)
        return d / np.linalg.norm(d)

    def joint_position_in_parent(self, i: int) -> np.ndarray:
        """(3,) position p_i of joint i (1-based) in link i−1's frame, metres."""
        if i == 1:
            return np.array([0.0, 0.0, float(self.base_size_m[2])])
        return self.link_lengths_m[i - 2] * self.link_dir(i - 1)

    def link_box(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Box of link i (0 = base) in its frame: (centre (3,), half-extent axes (3, 3))."""
        if i == 0:
            sx, sy, sz = self.base_size_m
            return np.array([0.0, 0.0, sz / 2]), np.diag([sx / 2, sy / 2, sz / 2])
        return chain_mjcf.link_box(
            self.link_dir(i), self.link_lengths_m[i - 1], self.link_widths_m[i - 1]
        )

    def base_pose(self) -> Pose:
        """T_W_L0: the pedestal on the ground."""
        x, y = self.base_xy_m
        return Pose(so3.rot_z(math.radians(self.base_yaw_deg)), np.array([x, y, 0.0]))

    def camera_angles_rad(self) -> tuple[float, float, float]:
        """(tilt, azimuth, yaw) radians; those left as None are drawn from ``seed``."""
        u = np.random.default_rng([int(self.seed), 0xCA3E]).random(3)  # always three draws
        tilt = self.tilt_deg
        if tilt is None:
            tilt = self.min_tilt_deg + (self.max_tilt_deg - self.min_tilt_deg) * u[0]
        az = self.azimuth_deg if self.azimuth_deg is not None else 360.0 * u[1]
        yaw = self.yaw_deg if self.yaw_deg is not None else 60.0 * u[2] - 30.0
        return math.radians(tilt), math.radians(az), math.radians(yaw)

    def intrinsics(self) -> Intrinsics:
        return intrinsics_from_fovy(self.width, self.height, self.fovy_deg)

    def depth_noise(self) -> _render.DepthNoise:
        return _render.depth_noise_of(self, self.intrinsics().fy)


# --------------------------------------------------------------------------------------------
# Kinematics without MuJoCo (NumPy float64)
# --------------------------------------------------------------------------------------------


def joint_transform(config: ChainConfig, i: int, q_i: float) -> Pose:
    """T_{L(i−1) Li} at joint value q_i (module docstring: signs)."""
    a, p = config.axis(i), config.joint_position_in_parent(i)
    if config.joint_types[i - 1] == "revolute":
        return Pose(so3.axis_angle_matrix(a, float(q_i)), p)
    return Pose(np.eye(3), p + float(q_i) * a)


def forward_kinematics(config: ChainConfig, q: np.ndarray, T_ref_L0: Pose | None = None):
    """q (n,) -> [T_ref_Li for i = 0..n] (``T_ref_L0``: the base in the wanted frame, default
    W from ``config.base_pose()``)."""
    q = np.asarray(q, float)
    if q.shape != (config.num_joints,):
        raise ValueError(f"q must have shape ({config.num_joints},), got {q.shape}")
    poses = [config.base_pose() if T_ref_L0 is None else T_ref_L0]
    for i in range(1, config.num_joints + 1):
        poses.append(compose_np(poses[-1], joint_transform(config, i, q[i - 1])))
    return poses


def link_corners(config: ChainConfig, poses: list[Pose]) -> np.ndarray:
    """(n+1, 8, 3) box corners of every link in the frame of ``poses`` (T_ref_Li)."""
    out = []
    for i, T in enumerate(poses):
        R, t = as_numpy(T)
        out.append(chain_mjcf.box_corners(*config.link_box(i)) @ R.T + t)
    return np.array(out)


def _range_samples(config: ChainConfig) -> np.ndarray:
    """(M, n) joint configurations: the 2^n corners of the range box, its centre, and
    ``view_samples`` uniform draws (seeded from the config's kinematics, not its seed)."""
    lo = np.array([r[0] for r in config.joint_ranges])
    hi = np.array([r[1] for r in config.joint_ranges])
    n = config.num_joints
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T
    draws = np.random.default_rng(0x5EE).random((config.view_samples, n))
    return lo + np.concatenate([corners, [np.full(n, 0.5)], draws]) * (hi - lo)


def workspace_points(config: ChainConfig) -> np.ndarray:
    """(M, 3) link corners in W over the sampled joint ranges (``_range_samples``)."""
    pts = [link_corners(config, forward_kinematics(config, q)) for q in _range_samples(config)]
    return np.concatenate(pts).reshape(-1, 3)


def camera_pose(config: ChainConfig, pts_W: np.ndarray | None = None) -> Pose:
    """T_W_cam: looking at the centre of the workspace's bounding box (module docstring)."""
    pts = workspace_points(config) if pts_W is None else pts_W
    target = (pts.min(axis=0) + pts.max(axis=0)) / 2
    T = camera_pose_in_plane(*config.camera_angles_rad(), config.camera_distance_m)
    return Pose(T.R, T.t + target)


def view_violation(config: ChainConfig, pts_W: np.ndarray | None = None) -> str | None:
    """None if, over the sampled joint ranges, every link corner stays above the ground and
    inside the image (``view_margin_px``) in front of the near plane and the ground fills the
    view; else the reason, as a sentence."""
    pts = workspace_points(config) if pts_W is None else pts_W
    if pts[:, 2].min() < -1e-9:
        return (
            f"the chain goes below the ground (z_W = {pts[:, 2].min():.3f} m) over its joint "
            "ranges; narrow joint_ranges or change the link directions"
        )
    R_wc, t_wc = as_numpy(camera_pose(config, pts))
    pc = (pts - t_wc) @ R_wc  # R_wcᵀ (p − t)
    intr = config.intrinsics()
    if pc[:, 2].min() <= config.near_m:
        return f"the chain comes closer than near_m={config.near_m} m to the camera"
    uv = project_points(pc, intr.fx, intr.fy, intr.cx, intr.cy)
    m = config.view_margin_px
    out = (uv[:, 0] < m) | (uv[:, 0] > intr.width - 1 - m)
    out |= (uv[:, 1] < m) | (uv[:, 1] > intr.height - 1 - m)
    if out.any():
        return (
            f"the chain leaves the {intr.width}x{intr.height} image over its joint ranges "
            f"(a corner projects to {uv[out][0].round(1).tolist()}); increase "
            f"camera_distance_m ({config.camera_distance_m} m) or fovy_deg"
        )
    half = config.background_size_m / 2
    w1, h1 = intr.width - 1, intr.height - 1
    for u, v in ((0, 0), (w1, 0), (0, h1), (w1, h1)):
        d = R_wc @ np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0])
        s = -t_wc[2] / d[2] if d[2] < -1e-9 else np.inf
        hit = t_wc + s * d
        if not (np.isfinite(s) and max(abs(hit[0]), abs(hit[1])) <= half and s <= config.far_m):
            return (
                "the ground does not fill the view; enlarge background_size_m/far_m or "
                "reduce the tilt"
            )
    return None


def fit_camera_distance(config: ChainConfig, lo_m: float = 0.6, hi_m: float = 4.0) -> float:
    """Smallest ``camera_distance_m`` on a 5 cm grid in [lo_m, hi_m] at which the view check
    passes; ValueError if none does."""
    pts = workspace_points(config)
    for d in np.arange(lo_m, hi_m + 1e-9, 0.05):
        if view_violation(dataclasses.replace(config, camera_distance_m=float(d)), pts) is None:
            return float(round(d, 3))
    raise ValueError(f"{config.name}: no camera distance in [{lo_m}, {hi_m}] m keeps it in view")


# --------------------------------------------------------------------------------------------
# Named worlds and the generator
# --------------------------------------------------------------------------------------------


def _fitted(config: ChainConfig, overrides: dict) -> ChainConfig:
    if "camera_distance_m" in overrides:
        return config
    return dataclasses.replace(config, camera_distance_m=fit_camera_distance(config))


def arm_rrr(**overrides) -> ChainConfig:
    """Waist (about z), shoulder and elbow (about y, parallel): an industrial arm's first three
    joints. At q = 0 the upper arm and forearm point along x of the base. The camera distance
    is fitted (``fit_camera_distance``) unless given."""
    return _fitted(ChainConfig(**{"name": "arm_rrr", **overrides}), overrides)


def arm_rpr(**overrides) -> ChainConfig:
    """Waist (about z), a horizontal telescoping boom (slides along x, its own direction) and
    a wrist pitch (about y). The camera distance is fitted unless given."""
    kw = dict(
        name="arm_rpr",
        joint_types=("revolute", "prismatic", "revolute"),
        joint_axes=((0, 0, 1), (1, 0, 0), (0, 1, 0)),
        link_dirs=((0, 0, 1), (1, 0, 0), (1, 0, 0)),
        link_lengths_m=(0.22, 0.24, 0.16),
        link_widths_m=(0.08, 0.06, 0.05),
        joint_ranges=((-1.0, 1.0), (-0.08, 0.10), (-1.2, 1.0)),
    )
    return _fitted(ChainConfig(**{**kw, **overrides}), overrides)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _draw_chain(rng: np.random.Generator, n: int, seed: int) -> ChainConfig:
    types, axes, dirs, lengths, ranges = [], [], [], [], []
    d = np.array([0.0, 0.0, 1.0])
    for i in range(n):
        # The first link rises from the pedestal; later ones bend away from their parent.
        d = d + (0.6 if i == 0 else 1.0) * _random_unit(rng)
        d = d / np.linalg.norm(d)
        kind = "prismatic" if rng.random() < 0.35 else "revolute"
        if kind == "revolute":
            a = _random_unit(rng)
            a -= 0.7 * (a @ d) * d  # mostly across the link: a swing rather than a spin
            span = math.radians(rng.uniform(35, 75))
            centre = rng.uniform(-0.3, 0.3) * span
            ranges.append((centre - span, centre + span))
        else:
            a = d.copy() if rng.random() < 0.5 else _random_unit(rng)  # telescoping or not
            ranges.append((-rng.uniform(0.03, 0.06), rng.uniform(0.05, 0.10)))
        types.append(kind)
        axes.append(tuple(float(x) for x in a / np.linalg.norm(a)))
        dirs.append(tuple(float(x) for x in d))
        lengths.append(float(rng.uniform(0.12, 0.26)))
    return ChainConfig(
        name=f"random_chain_{seed}",
        seed=seed,
        joint_types=tuple(types),
        joint_axes=tuple(axes),
        link_dirs=tuple(dirs),
        link_lengths_m=tuple(lengths),
        link_widths_m=tuple(0.07 - 0.008 * i for i in range(n)),
        joint_ranges=tuple(ranges),
        tilt_deg=None,
    )


def random_chain(seed: int, num_joints: int | None = None, **overrides) -> ChainConfig:
    """A seeded random chain of ``num_joints`` (None: drawn in 2..4) joints, in view.

    Joint types (prismatic with probability 0.35), axes, link directions, lengths
    (0.12–0.26 m) and ranges (revolute ±35–75°, prismatic −3..−6 to +5..+10 cm) and the
    camera's angles are drawn from ``seed``; draws that go below the ground are redrawn and
    the camera distance is the smallest that keeps every link corner in view
    (``fit_camera_distance``). Same seed, same chain.
    """
    if num_joints is not None and not 2 <= num_joints <= 4:
        raise ValueError(f"num_joints must be in 2..4 or None, got {num_joints}")
    for attempt in range(100):
        rng = np.random.default_rng([int(seed), 0xC4A1, attempt])
        n = int(rng.integers(2, 5)) if num_joints is None else int(num_joints)
        config = dataclasses.replace(_draw_chain(rng, n, int(seed)), **overrides)
        if workspace_points(config)[:, 2].min() < 0:
            continue
        try:
            return dataclasses.replace(config, camera_distance_m=fit_camera_distance(config))
        except ValueError:
            continue
    raise RuntimeError(f"random_chain({seed}): no chain in view after 100 draws")
