"""The T-shape world (paper Section III-A): MJCF built from parameters, RGB-D capture, truth.

Frames (all right-handed):

- ``W`` (world = plane frame, MuJoCo's world frame): origin at the plane centre, x and y span
  the plane of motion, z is the plane normal pointing toward the camera. Gravity is off, so
  the plane's orientation has no dynamic effect; only the camera pose sees it.
- ``B`` (body frame of the T): origin at the centre of the bar on the T's BOTTOM face, x along
  the bar, the stem extends toward -y, z = plane normal; the textured top face is z = thickness.
  At q = 0, B = W.
- ``F`` (the joints' frame): axes = W's axes (slide 1 along x, slide 2 along y, hinge about z),
  origin on the hinge axis. The hinge passes through ``hinge_xy_m`` in B (the bar centre by
  default: a point of the body, not its centroid, which lies on the stem side).
- ``cam`` (OpenCV): x right, y down, z forward; MuJoCo's camera convention is converted in
  ``kpservo.sim.camera`` (the one place for it).

Kinematics: p_W = Rz(q3) (p_B - a) + a + (q1, q2, 0), with a = (hinge_xy_m, 0). A command
``u = (v1, v2, w)`` (m/s, m/s, rad/s) is the joint velocity: q_dot = u.

Velocity actuation ("kinematic" mode, default): MuJoCo ``velocity`` actuators (force
kv (u - q_dot)) hold the joint velocities, and at the start of each control interval qvel is
set to u. The body's centre of mass is placed on the hinge axis, so the joint-space mass
matrix is diagonal and constant (no centrifugal coupling of the hinge into the slides): with no
gravity and no contacts, q_ddot = 0 and q advances by exactly u dt, while the physics (joint
limits, integrator) still runs in every substep. ``velocity_mode="actuator"`` leaves qvel alone,
so q_dot follows u with the first-order lag mass/kv. Rendering never sees the mass distribution.
"""

from __future__ import annotations

import dataclasses
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.geometry import so3  # noqa: E402
from kpservo.geometry.pinhole import project_points  # noqa: E402
from kpservo.geometry.se3 import Pose, as_numpy, compose_np, inverse_np  # noqa: E402
from kpservo.lens import Distortion  # noqa: E402
from kpservo.rgbd import Intrinsics, RGBDFrame  # noqa: E402
from kpservo.sim import render as _render  # noqa: E402
from kpservo.sim import tshape_mjcf  # noqa: E402
from kpservo.sim.camera import camera_pose_in_plane, intrinsics_from_fovy  # noqa: E402, F401


@dataclasses.dataclass(frozen=True)
class TShapeConfig:
    """Parameters of one T-shape world. Frozen: build a new one with ``dataclasses.replace``.

    Angles with ``None`` are drawn from ``seed`` (uniform; tilt in [0, max_tilt_deg]).
    """

    seed: int = 0  # seeds plane angles left as None, textures, reset draws and depth noise
    # --- camera -------------------------------------------------------------------------------
    width: int = 640  # image width, pixels
    height: int = 400  # image height, pixels
    fovy_deg: float = 45.0  # MuJoCo vertical field of view, degrees (fy = (H/2)/tan(fovy/2))
    camera_distance_m: float = 1.0  # camera centre to plane centre, along the optical axis
    near_m: float = 0.05  # OpenGL near clipping plane, metres
    far_m: float = 6.0  # OpenGL far clipping plane, metres
    lens_model: str = "brown_conrady"  # "brown_conrady" or "fisheye" (kpservo.lens)
    lens_coeffs: tuple[float, ...] = ()  # OpenCV order; () = pinhole (sim.camera.LensWarp)
    # --- plane of motion relative to the camera -----------------------------------------------
    tilt_deg: float | None = None  # angle between optical axis and plane normal (None: drawn)
    max_tilt_deg: float = 30.0  # upper bound of a drawn tilt
    azimuth_deg: float | None = None  # direction (in the plane) toward which the camera leans
    yaw_deg: float | None = None  # rotation of the camera about its axis vs the joint axes
    # --- body ---------------------------------------------------------------------------------
    bar_size_m: tuple[float, float] = (0.20, 0.05)  # bar length (x) and width (y)
    stem_size_m: tuple[float, float] = (0.05, 0.15)  # stem width (x) and length (-y)
    thickness_m: float = 0.02  # slab thickness; the top face is at z = thickness in B
    hinge_xy_m: tuple[float, float] = (0.0, 0.0)  # hinge axis point in B (must be on the T)
    mass_kg: float = 0.25  # body mass (plywood-like); the COM is put on the hinge axis
    # --- joints and actuation -----------------------------------------------------------------
    slide_range_m: float = 0.10  # both slides limited to [-r, r]
    hinge_range_deg: float = 150.0  # hinge limited to [-r, r]
    dt_s: float = 0.1  # control interval, seconds
    substeps: int = 10  # physics steps per control interval (timestep = dt_s / substeps)
    velocity_mode: str = "kinematic"  # "kinematic" (q_dot = u exactly) or "actuator" (lag)
    kv_slide: float = 50.0  # velocity-actuator gain of the slides, N s/m
    kv_hinge: float = 1.0  # velocity-actuator gain of the hinge, N m s/rad
    view_margin_px: float = 4.0  # every body point stays this far inside the image
    # --- appearance ---------------------------------------------------------------------------
    top_texture: str | None = None  # image file for the top face (None: procedural, seeded)
    background_texture: str | None = None  # image file for the background (None: procedural)
    top_texture_px: int = 512  # procedural top texture size (covers the T's bounding box)
    background_texture_px: int = 1024  # procedural background texture size
    background_tile_m: float = 2.0  # background texture repeats every this many metres
    background_size_m: float = 5.0  # side of the square background quad
    shadows: bool = False  # the body casts a shadow on the background (moving dark edges)
    antialias_samples: int = 4  # MSAA samples of the RGB image
    # --- depth sensor -------------------------------------------------------------------------
    depth_sigma_rel: float = 0.02  # depth noise std as a fraction of z (OAK-D: 2 %)
    depth_noise_kind: str = "iid"  # "iid", "correlated" (stress) or "stereo" (OAK-D-like)
    depth_corr_px: float = 8.0  # correlation length of the correlated/stereo fields, pixels
    depth_hole_rate: float = 0.0  # fraction of depth pixels with no reading (blobs)
    # the stereo kind (sim.render.DepthNoise: model, defaults and their sources)
    depth_disparity_sigma_px: float = 0.1  # σ_d, pixels
    depth_baseline_m: float = 0.075  # stereo baseline (OAK-D Pro)
    depth_static_fraction: float = 0.7  # share of the disparity variance fixed for the camera
    depth_scale_bias: float = 0.005  # static relative depth-scale error
    depth_flying_px: int = 3  # flying-pixel band at depth discontinuities, ± pixels
    depth_subpixel_bits: int | None = None  # disparity quantisation (None: off)

    def __post_init__(self) -> None:
        def bad(name, value, why):
            raise ValueError(f"TShapeConfig.{name}={value!r}: {why}")

        if not (self.fovy_deg > 0 and self.fovy_deg < 180):
            bad("fovy_deg", self.fovy_deg, "must lie in (0, 180) degrees")
        if self.width <= 0 or self.height <= 0:
            bad("width/height", (self.width, self.height), "image size must be positive")
        if not self.camera_distance_m > self.near_m:
            bad("camera_distance_m", self.camera_distance_m, "must exceed near_m")
        if not 0 < self.near_m < self.far_m:
            bad("near_m/far_m", (self.near_m, self.far_m), "need 0 < near < far")
        try:
            Distortion(self.lens_model, tuple(self.lens_coeffs))
        except ValueError as e:
            bad("lens_model/lens_coeffs", (self.lens_model, self.lens_coeffs), str(e))
        if not 0 <= self.max_tilt_deg < 80:
            bad("max_tilt_deg", self.max_tilt_deg, "must lie in [0, 80)")
        if self.tilt_deg is not None and not 0 <= self.tilt_deg < 80:
            bad("tilt_deg", self.tilt_deg, "must lie in [0, 80)")
        for name in ("bar_size_m", "stem_size_m"):
            v = getattr(self, name)
            if len(v) != 2 or min(v) <= 0:
                bad(name, v, "needs two positive lengths")
        if self.stem_size_m[0] > self.bar_size_m[0]:
            bad("stem_size_m", self.stem_size_m, "the stem must not be wider than the bar")
        if not self.thickness_m > 0:
            bad("thickness_m", self.thickness_m, "must be positive")
        if not self.mass_kg > 0:
            bad("mass_kg", self.mass_kg, "must be positive")
        if not self.slide_range_m > 0:
            bad("slide_range_m", self.slide_range_m, "must be positive")
        if not 0 < self.hinge_range_deg <= 179:
            bad("hinge_range_deg", self.hinge_range_deg, "must lie in (0, 179]")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0) or self.substeps < 1:
            bad("dt_s/substeps", (self.dt_s, self.substeps), "need dt_s > 0, substeps >= 1")
        if self.velocity_mode not in ("kinematic", "actuator"):
            bad("velocity_mode", self.velocity_mode, "must be 'kinematic' or 'actuator'")
        if not (self.kv_slide > 0 and self.kv_hinge > 0):
            bad("kv_slide/kv_hinge", (self.kv_slide, self.kv_hinge), "must be positive")
        if not _point_in_t(np.array(self.hinge_xy_m, float), self.bar_size_m, self.stem_size_m):
            bad("hinge_xy_m", self.hinge_xy_m, "the hinge must pass through a point of the T")
        for name in ("top_texture", "background_texture"):
            path = getattr(self, name)
            if path is not None and not os.path.isfile(path):
                bad(name, path, "texture file not found")
        if self.background_tile_m <= 0 or self.background_size_m <= 0:
            bad("background_*_m", self.background_size_m, "must be positive")
        # DepthNoise validates the depth fields with its own messages.
        self.depth_noise()

    @property
    def timestep_s(self) -> float:
        """Physics timestep, seconds."""
        return self.dt_s / self.substeps

    def depth_noise(self) -> _render.DepthNoise:
        return _render.depth_noise_of(self, self.intrinsics().fx)

    def plane_angles_rad(self) -> tuple[float, float, float]:
        """(tilt, azimuth, yaw) in radians; those left as None are drawn from ``seed``."""
        rng = np.random.default_rng([int(self.seed), 0x9A1E])
        draws = rng.random(3)  # always three draws, so fixing one angle leaves the others
        tilt = self.tilt_deg if self.tilt_deg is not None else self.max_tilt_deg * draws[0]
        az = self.azimuth_deg if self.azimuth_deg is not None else 360.0 * draws[1]
        yaw = self.yaw_deg if self.yaw_deg is not None else 360.0 * draws[2]
        return math.radians(tilt), math.radians(az), math.radians(yaw)

    def intrinsics(self) -> Intrinsics:
        """The pinhole of MuJoCo's camera (``sim.camera.intrinsics_from_fovy``) and the lens
        the rendered frames pass through (none by default)."""
        lens = Distortion(self.lens_model, tuple(self.lens_coeffs))
        return intrinsics_from_fovy(self.width, self.height, self.fovy_deg, lens)


# --------------------------------------------------------------------------------------------
# Geometry (NumPy float64, no MuJoCo)
# --------------------------------------------------------------------------------------------


def _point_in_t(p: np.ndarray, bar, stem) -> bool:
    bw, bh = bar
    sw, sh = stem
    x, y = float(p[0]), float(p[1])
    in_bar = abs(x) <= bw / 2 and abs(y) <= bh / 2
    in_stem = abs(x) <= sw / 2 and -bh / 2 - sh <= y <= -bh / 2
    return in_bar or in_stem


def t_outline(config: TShapeConfig) -> np.ndarray:
    """(8, 2) float64: the T's outline in B (x, y), counter-clockwise seen from +z."""
    bw, bh = config.bar_size_m
    sw, sh = config.stem_size_m
    return np.array(
        [
            [-bw / 2, bh / 2],
            [-bw / 2, -bh / 2],
            [-sw / 2, -bh / 2],
            [-sw / 2, -bh / 2 - sh],
            [sw / 2, -bh / 2 - sh],
            [sw / 2, -bh / 2],
            [bw / 2, -bh / 2],
            [bw / 2, bh / 2],
        ]
    )


def top_face_corners(config: TShapeConfig) -> np.ndarray:
    """(8, 3) float64: the corners of the textured top face in B, metres (z = thickness)."""
    xy = t_outline(config)
    return np.concatenate([xy, np.full((8, 1), config.thickness_m)], axis=1)


def sample_top_face(config: TShapeConfig, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float64 points uniform over the top face, in B, metres."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng([int(seed), 0x70F])
    bw, bh = config.bar_size_m
    sw, sh = config.stem_size_m
    a_bar, a_stem = bw * bh, sw * sh
    on_bar = rng.random(n) < a_bar / (a_bar + a_stem)
    r = rng.random((n, 2))
    bar = np.stack([(r[:, 0] - 0.5) * bw, (r[:, 1] - 0.5) * bh], axis=1)
    stem = np.stack([(r[:, 0] - 0.5) * sw, -bh / 2 - r[:, 1] * sh], axis=1)
    xy = np.where(on_bar[:, None], bar, stem)
    return np.concatenate([xy, np.full((n, 1), config.thickness_m)], axis=1)


def body_pose_plane(q: np.ndarray, config: TShapeConfig) -> Pose:
    """T_W_B at joint positions q = (q1 m, q2 m, q3 rad): Rz(q3)(p - a) + a + (q1, q2, 0)."""
    q = np.asarray(q, float)
    if q.shape != (3,):
        raise ValueError(f"q must have shape (3,), got {q.shape}")
    a = np.array([*config.hinge_xy_m, 0.0])
    R = so3.rot_z(q[2])
    return Pose(R, a - R @ a + np.array([q[0], q[1], 0.0]))


def project_np(points_cam: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) raw pixels (u, v) through ``intr``'s lens, float64."""
    uv = project_points(np.asarray(points_cam, float), intr.fx, intr.fy, intr.cx, intr.cy)
    return uv if intr.is_pinhole else intr.distort_points(uv)


def body_hull_points_plane(config: TShapeConfig) -> np.ndarray:
    """(M, 3) points in W whose convex hull, per hinge angle, covers every position of the body
    over the joint range: the outline at both faces, at the four slide-range corners, for hinge
    angles every 0.5 deg over the range. (For a fixed rotation the image of a plane region under
    perspective is convex, so the slide corners bound it; the view margin covers the gaps
    between sampled angles.)"""
    xy = t_outline(config)
    hull = np.concatenate(
        [
            np.concatenate([xy, np.zeros((8, 1))], axis=1),
            np.concatenate([xy, np.full((8, 1), config.thickness_m)], axis=1),
        ]
    )
    r = config.slide_range_m
    hr = math.radians(config.hinge_range_deg)
    thetas = np.linspace(-hr, hr, int(math.ceil(4 * config.hinge_range_deg)) + 1)
    a = np.array([*config.hinge_xy_m, 0.0])
    c, s = np.cos(thetas), np.sin(thetas)
    Rz = np.zeros((len(thetas), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    rotated = np.einsum("tij,nj->tni", Rz, hull - a) + a  # (T, 16, 3)
    slides = np.array([[s1, s2, 0.0] for s1 in (-r, r) for s2 in (-r, r)])
    return (rotated[:, None, :, :] + slides[None, :, None, :]).reshape(-1, 3)


def view_violation(
    config: TShapeConfig, T_cam_W: Pose, hull_W: np.ndarray | None = None
) -> str | None:
    """None if every body point stays inside the image (with ``view_margin_px``) over the
    whole joint range and the background fills the view; else the reason, as a sentence."""
    intr = config.intrinsics()
    R_cw, t_cw = as_numpy(T_cam_W)
    pw = body_hull_points_plane(config) if hull_W is None else hull_W
    pc = pw @ R_cw.T + t_cw
    m = config.view_margin_px
    r = config.slide_range_m
    if np.any(pc[:, 2] <= config.near_m):
        return f"the body comes closer than near_m={config.near_m} m to the camera"
    uv = project_np(pc, intr)
    # With a lens the body must be inside the raw image and inside the pinhole rendering that
    # the raw image is resampled from (LensWarp): both projections are checked.
    uv = uv if intr.is_pinhole else np.concatenate([uv, project_np(pc, intr.pinhole())])
    out = (
        ~np.all(np.isfinite(uv), axis=1)
        | (uv[:, 0] < m)
        | (uv[:, 0] > intr.width - 1 - m)
        | (uv[:, 1] < m)
        | (uv[:, 1] > intr.height - 1 - m)
    )
    if np.any(out):
        bad = np.where(np.isfinite(uv), uv, np.inf)[out]  # the farthest of the points out
        worst = bad[np.argmax(np.abs(bad - [intr.cx, intr.cy]).max(axis=1))]
        return (
            f"takes the body out of view: over the joint range (slides ±{r} m, hinge "
            f"±{config.hinge_range_deg} deg) a body point projects to pixel "
            f"({worst[0]:.1f}, {worst[1]:.1f}), outside the {intr.width}x{intr.height} image "
            f"with a {m} px margin; reduce the ranges or the tilt, or widen fovy_deg"
        )
    # Background: the rays of the four image corners must hit the quad.
    R_wc = R_cw.T
    c_w = -R_wc @ t_cw
    half = config.background_size_m / 2
    w1, h1 = intr.width - 1, intr.height - 1
    for u, v in ((0, 0), (w1, 0), (0, h1), (w1, h1)):
        d = R_wc @ np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0])
        if d[2] >= -1e-9:
            return "an image corner sees above the horizon (tilt too large)"
        s = -c_w[2] / d[2]
        hit = c_w + s * d
        if max(abs(hit[0]), abs(hit[1])) > half or s > config.far_m:
            return (
                f"the background ({config.background_size_m} m square, far {config.far_m} m) "
                "does not fill the view; enlarge background_size_m/far_m"
            )
    return None


def check_view(config: TShapeConfig, T_cam_W: Pose, what: str = "plane") -> None:
    """Raise ValueError (naming ``what``) if ``view_violation`` finds a problem."""
    why = view_violation(config, T_cam_W)
    if why is not None:
        raise ValueError(f"{what}: {why}")


# --------------------------------------------------------------------------------------------
# MJCF
# --------------------------------------------------------------------------------------------


def build_mjcf(config: TShapeConfig, T_W_cam: Pose) -> tuple[str, dict[str, bytes]]:
    """-> (MJCF XML string, assets dict {filename: PNG bytes}) of the world."""
    return tshape_mjcf.build_mjcf(config, T_W_cam, t_outline(config))


def build_model(config: TShapeConfig, T_W_cam: Pose) -> mujoco.MjModel:
    xml, assets = build_mjcf(config, T_W_cam)
    return mujoco.MjModel.from_xml_string(xml, assets)


# --------------------------------------------------------------------------------------------
# World
# --------------------------------------------------------------------------------------------


class TShapeWorld(_render.RenderedWorld):
    """A T-shape on two slides and a hinge, seen by an overhead RGB-D camera.

    Implements ``RGBDSource`` (``intrinsics``, ``capture``, ``close``) and ``Actuator``
    (``num_inputs = 3``, ``apply(u, dt)``, ``stop``). The renderer is created on the first
    capture, so kinematics-only use needs no GL context.

    Ground truth (NumPy float64, ``Pose`` holding NumPy arrays): ``T_cam_W``, ``body_pose_cam``,
    ``relative_pose``, ``joint_frame``, ``body_twist_cam``, ``top_face_points``,
    ``project_points``, ``visible``.
    """

    num_inputs = 3

    def __init__(self, config: TShapeConfig | None = None) -> None:
        self.config = config = config if config is not None else TShapeConfig()
        tilt, az, yaw = config.plane_angles_rad()
        self.T_W_cam = camera_pose_in_plane(tilt, az, yaw, config.camera_distance_m)
        self.T_cam_W = inverse_np(self.T_W_cam)
        check_view(
            config,
            self.T_cam_W,
            what=f"plane (tilt {math.degrees(tilt):.1f} deg, azimuth {math.degrees(az):.1f} deg)",
        )
        self._intrinsics = config.intrinsics()
        self._load_model(build_model(config, self.T_W_cam), "tshape")
        self.geom_ids = {
            n: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, n)
            for n in ("top", "bar", "stem", "background")
        }
        self.joint_range = np.asarray(self.model.jnt_range, float).copy()  # (3, 2)
        self.reset()

    # ---- RGBDSource / Actuator -------------------------------------------------------------

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def reset(self, seed: int | None = None, qpos: np.ndarray | None = None) -> np.ndarray:
        """Reset time, frame counter and depth-noise stream; q = qpos if given, else drawn
        uniformly within half the joint ranges from ``seed`` if given, else 0. -> q (3,)."""
        mujoco.mj_resetData(self.model, self.data)
        s = 0 if seed is None else int(seed)
        self._rng = np.random.default_rng([int(self.config.seed), s, 0xDE97])
        if qpos is not None:
            q = np.asarray(qpos, float)
        elif seed is not None:
            q = np.random.default_rng([int(self.config.seed), s, 0x9905]).uniform(
                0.5 * self.joint_range[:, 0], 0.5 * self.joint_range[:, 1]
            )
        else:
            q = np.zeros(3)
        self._frame_index = 0
        self.set_joint_positions(q)
        return self.qpos

    def set_joint_positions(self, q: np.ndarray) -> None:
        """Teleport to q = (q1 m, q2 m, q3 rad) with zero velocity; must lie in the ranges."""
        self._teleport(q, self.joint_range, "q1 m, q2 m, q3 rad")

    @property
    def qpos(self) -> np.ndarray:
        """(3,) joint positions (m, m, rad), a copy."""
        return self.data.qpos.copy()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def apply(self, u: np.ndarray, dt: float | None = None) -> None:
        """Hold joint velocity u = (v1 m/s, v2 m/s, w rad/s) for dt seconds (default
        ``config.dt_s``); dt must be a whole number of physics timesteps."""
        u = np.asarray(u, float)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            raise ValueError(f"u must be a finite (3,) vector, got {u!r}")
        dt = self.config.dt_s if dt is None else float(dt)
        n = round(dt / self.model.opt.timestep)
        if n < 1 or abs(n * self.model.opt.timestep - dt) > 1e-9 * max(1.0, dt):
            raise ValueError(
                f"dt={dt} s is not a whole number of physics timesteps "
                f"({self.model.opt.timestep} s)"
            )
        self.data.ctrl[:] = u
        if self.config.velocity_mode == "kinematic":
            self.data.qvel[:] = u
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)  # xpos/xmat of the new qpos, for truth/render

    def stop(self) -> None:
        self.data.ctrl[:] = 0.0
        self.data.qvel[:] = 0.0

    def capture(self, noisy: bool = True) -> RGBDFrame:
        """Render the current state: RGB and metric z-depth (with the config's depth noise
        unless ``noisy=False``). With MSAA on (``antialias_samples`` > 0) a pixel on a depth
        edge reads one of the two surfaces (the resolve picks one sample); interior pixels
        are exact (top face: micrometres from the true plane)."""
        return self._render_frame(float(self.data.time), noisy)

    # ---- ground truth ----------------------------------------------------------------------

    def pose_from_q(self, q: np.ndarray) -> Pose:
        """T_cam_B at joint positions q (forward kinematics without MuJoCo)."""
        return compose_np(self.T_cam_W, body_pose_plane(q, self.config))

    def body_pose_cam(self) -> Pose:
        """T_cam_B now, from MuJoCo's body pose (xpos, xmat): p_cam = R p_B + t."""
        T_W_B = Pose(
            self.data.xmat[self.body_id].reshape(3, 3).copy(), self.data.xpos[self.body_id].copy()
        )
        return compose_np(self.T_cam_W, T_W_B)

    @staticmethod
    def relative_pose(current: Pose, reference: Pose) -> Pose:
        """(R, t) with p_k = R p_0 + t for body points in camera coordinates (ARCHITECTURE
        convention): T_cam_B(k) ∘ T_cam_B(0)^-1."""
        return compose_np(current, inverse_np(reference))

    def joint_frame(self, q: np.ndarray | None = None) -> Pose:
        """T_cam_F: the joints' frame in camera coordinates (axes: slide 1, slide 2, hinge
        axis; origin on the hinge axis at slide positions q[:2], default the current ones).
        In F, u = (v1, v2, w) is the body twist [w_F; v_F] = [(0, 0, w); (v1, v2, 0)]."""
        q = self.qpos if q is None else np.asarray(q, float)
        origin = np.array([self.config.hinge_xy_m[0] + q[0], self.config.hinge_xy_m[1] + q[1], 0])
        return compose_np(self.T_cam_W, Pose(np.eye(3), origin))

    def body_twist_cam(self, u: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """(6,) spatial twist [w; v] in the camera frame produced by command u at q:
        d/dt p_cam = w x p_cam + v for every body point."""
        u = np.asarray(u, float)
        F = self.joint_frame(q)
        R, h = as_numpy(F)
        w = R @ np.array([0.0, 0.0, u[2]])
        v = R @ np.array([u[0], u[1], 0.0]) - np.cross(w, h)
        return np.concatenate([w, v])

    def top_face_corners(self) -> np.ndarray:
        """(8, 3) corners of the top face in B, metres."""
        return top_face_corners(self.config)

    def top_face_points(self, n: int, seed: int = 0) -> np.ndarray:
        """(n, 3) body-fixed points uniform on the top face, in B, metres."""
        return sample_top_face(self.config, n, seed)

    def project_points(
        self, points_body: np.ndarray, T_cam_B: Pose | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """points_body: (N, 3) in B -> (uv (N, 2) pixels, z (N,) metres) at pose T_cam_B
        (default: now)."""
        T = self.body_pose_cam() if T_cam_B is None else T_cam_B
        R, t = as_numpy(T)
        pc = np.asarray(points_body, float) @ R.T + t
        return project_np(pc, self._intrinsics), pc[:, 2]

    def visible(
        self,
        points_body: np.ndarray,
        depth: np.ndarray,
        T_cam_B: Pose | None = None,
        tol_m: float = 0.005,
    ) -> np.ndarray:
        """(N,) bool: projects inside the image and the depth at its nearest pixel agrees
        with its z within ``tol_m`` (pass a clean depth map, or a tolerance that covers the
        noise)."""
        uv, z = self.project_points(points_body, T_cam_B)
        ui = np.rint(uv[:, 0]).astype(int)
        vi = np.rint(uv[:, 1]).astype(int)
        W, H = self._intrinsics.width, self._intrinsics.height
        inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        d = np.zeros(len(z))
        d[inside] = depth[vi[inside], ui[inside]]
        return inside & (z > 0) & (d > 0) & (np.abs(d - z) <= tol_m)
