"""MuJoCo twin of the Sphero RVR+ under an overhead RGB-D camera (paper Section III-B).

Frames (right-handed):

- ``W`` (world = floor): origin on the floor below the camera, z up.
- ``B`` (robot): origin at the centre of the footprint on the floor, x forward, y left, z up;
  the textured top plate is at z = ``height_m``. Planar pose ``(x, y, theta)`` = B in W,
  theta counter-clockwise about z (a positive yaw rate is a left turn, as on the RVR).
- ``cam`` (OpenCV: x right, y down, z forward). Untilted, the camera looks straight down with
  x_cam = x_W and y_cam = -y_W; MuJoCo's camera convention is converted in ``kpservo.sim.camera``.

Motion model (kinematic, by design): ``apply(u, dt)`` integrates the skid-steer kinematics
below exactly (SE(2) exponential of a constant body twist) and writes the planar joints'
qpos; MuJoCo only poses and renders the body. A physical tread-contact model was not used:
tracked-vehicle friction in MuJoCo is stiff and solver-dependent, and what identification and
servoing need from the twin is a known, nonholonomic, slightly imperfect motion, which this
gives with every imperfection an explicit parameter. For ``u = [v, w]`` (m/s, rad/s):

    v_l, v_r = v - w b/2, v + w b/2                         commanded tread speeds
    v_l', v_r' = v_l (1 - a/2), v_r (1 + a/2)               tread asymmetry a
    v_x = (1 - s)(v_l' + v_r')/2,  w' = (1 - s)(v_r' - v_l')/b   longitudinal slip s
    v_y = -d w'                                             turning about a point d ahead

(b = track width). With a = s = d = 0 this is the ideal unicycle: no sideways motion, ever.

The camera (fovy → intrinsics, placement, MJCF element) comes from ``sim/camera.py``;
rendering, textures and depth noise from ``sim/render.py``; the SE(2) motion from
``geometry/se2.py``.
"""

from __future__ import annotations

import dataclasses
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.geometry import se2  # noqa: E402
from kpservo.geometry.pinhole import project_points  # noqa: E402
from kpservo.geometry.se3 import Pose, as_numpy, compose_np, inverse_np  # noqa: E402
from kpservo.rgbd import Intrinsics, RGBDFrame  # noqa: E402
from kpservo.sim import render as _render  # noqa: E402
from kpservo.sim.camera import (  # noqa: E402
    camera_pose_tilted_about_x,
    intrinsics_from_fovy,
    mjcf_camera,
    mjcf_render_settings,
    mjcf_sun,
)


@dataclasses.dataclass(frozen=True)
class RVRTwinConfig:
    """Parameters of the RVR+ twin. Frozen: build a new one with ``dataclasses.replace``."""

    seed: int = 0  # seeds the textures, depth noise and velocity noise
    # --- camera -------------------------------------------------------------------------------
    width: int = 640  # image width, pixels (OAK-D colour stream of the paper: 640x400)
    height: int = 400  # image height, pixels
    fovy_deg: float = 47.0  # vertical FOV, degrees: OAK-D Pro colour HFOV ~69 deg at 16:10
    camera_height_m: float = 1.0  # camera centre above the floor, metres
    camera_tilt_deg: float = 0.0  # tilt of the optical axis from vertical, about W's x axis
    camera_yaw_deg: float = 0.0  # rotation of the camera about its optical axis
    near_m: float = 0.05  # OpenGL near clipping plane, metres
    far_m: float = 6.0  # OpenGL far clipping plane, metres
    # --- robot geometry (Sphero RVR: 216 x 185 x 114 mm) ---------------------------------------
    length_m: float = 0.216  # footprint along x (forward)
    width_m: float = 0.185  # footprint along y, treads included
    height_m: float = 0.114  # floor to the top plate
    track_width_m: float = 0.155  # distance between the tread centre lines (nominal)
    # --- motion model -------------------------------------------------------------------------
    track_asymmetry: float = 0.01  # right tread faster by this fraction (a); drifts left
    slip: float = 0.03  # longitudinal slip (s): both treads deliver (1 - s) of their speed
    icr_offset_m: float = 0.004  # in-place turns pivot about a point this far ahead (d)
    velocity_noise_rel: float = 0.0  # per-apply multiplicative noise on (v, w), std fraction
    max_linear_m_s: float = 2.0  # saturation of |v| (the RVR's drive_rc_si_units limit)
    max_angular_rad_s: float = math.radians(624.0)  # saturation of |w| (RVR: 624 deg/s)
    dt_s: float = 0.1  # default control interval, seconds (10 fps camera)
    # --- appearance ---------------------------------------------------------------------------
    top_texture_px: int = 512  # procedural top-plate texture size (spans the plate)
    floor_texture_px: int = 1024  # procedural floor texture size
    floor_tile_m: float = 2.0  # the floor texture repeats every this many metres
    floor_size_m: float = 6.0  # side of the square floor
    antialias_samples: int = 4  # MSAA samples of the RGB image
    # --- depth sensor -------------------------------------------------------------------------
    depth_sigma_rel: float = 0.02  # depth noise std as a fraction of z (OAK-D: 2 %)
    depth_noise_kind: str = "iid"  # "iid" or "correlated" (stereo-like smooth field)
    depth_hole_rate: float = 0.0  # fraction of depth pixels with no reading (blobs)

    def __post_init__(self) -> None:
        def bad(name, why):
            raise ValueError(f"RVRTwinConfig.{name}={getattr(self, name)!r}: {why}")

        if not 0 < self.fovy_deg < 180:
            bad("fovy_deg", "must lie in (0, 180) degrees")
        if self.width <= 0 or self.height <= 0:
            bad("width", "image size must be positive")
        if not 0 < self.near_m < self.far_m:
            bad("near_m", "need 0 < near_m < far_m")
        if not self.camera_height_m > self.height_m + self.near_m:
            bad("camera_height_m", "the camera must be above the robot plus near_m")
        if not 0 <= self.camera_tilt_deg < 60:
            bad("camera_tilt_deg", "must lie in [0, 60)")
        for name in ("length_m", "width_m", "height_m", "track_width_m", "dt_s", "floor_size_m"):
            if not getattr(self, name) > 0:
                bad(name, "must be positive")
        if self.track_width_m > self.width_m:
            bad("track_width_m", "the treads must lie within the footprint")
        if not -0.5 < self.track_asymmetry < 0.5:
            bad("track_asymmetry", "must lie in (-0.5, 0.5)")
        if not 0 <= self.slip < 1:
            bad("slip", "must lie in [0, 1)")
        if not self.velocity_noise_rel >= 0:
            bad("velocity_noise_rel", "must be >= 0")
        self.depth_noise()  # validates the depth fields with DepthNoise's messages

    def depth_noise(self) -> _render.DepthNoise:
        return _render.DepthNoise(
            sigma_rel=self.depth_sigma_rel,
            kind=self.depth_noise_kind,
            hole_rate=self.depth_hole_rate,
        )

    def intrinsics(self) -> Intrinsics:
        """The pinhole of MuJoCo's camera (``sim.camera.intrinsics_from_fovy``)."""
        return intrinsics_from_fovy(self.width, self.height, self.fovy_deg)

    def camera_pose_world(self) -> Pose:
        """T_W_cam (OpenCV camera in W), NumPy float64: looks at W's origin from
        ``camera_height_m``, tilted about W's x axis by ``camera_tilt_deg``."""
        return camera_pose_tilted_about_x(
            math.radians(self.camera_tilt_deg),
            math.radians(self.camera_yaw_deg),
            self.camera_height_m,
        )


def body_velocity(u: np.ndarray, config: RVRTwinConfig) -> np.ndarray:
    """u = (v m/s, w rad/s) -> body-frame twist (v_x m/s, v_y m/s, w' rad/s) of B's origin,
    after saturation, tread asymmetry, slip and the turning-point offset (module docstring)."""
    v = float(np.clip(u[se2.CMD_V], -config.max_linear_m_s, config.max_linear_m_s))
    w = float(np.clip(u[se2.CMD_OMEGA], -config.max_angular_rad_s, config.max_angular_rad_s))
    b, a, s = config.track_width_m, config.track_asymmetry, config.slip
    vl, vr = (v - 0.5 * w * b) * (1 - 0.5 * a), (v + 0.5 * w * b) * (1 + 0.5 * a)
    vx = (1 - s) * 0.5 * (vl + vr)
    wz = (1 - s) * (vr - vl) / b
    return np.array([vx, -config.icr_offset_m * wz, wz])


def build_mjcf(config: RVRTwinConfig) -> tuple[str, dict[str, bytes]]:
    """-> (MJCF XML, assets {filename: PNG bytes}) of the floor, the robot and the camera."""
    L, Wd, H = config.length_m, config.width_m, config.height_m
    T_W_cam = config.camera_pose_world()
    # Top plate: one quad, the texture spans it once (no repeats); v = 0 is the image's top row
    # and lies at +x (forward), so the texture reads upright with the robot facing "up".
    px, py = 0.48 * L, 0.46 * Wd
    plate = np.array([[px, py, 0], [-px, py, 0], [-px, -py, 0], [px, -py, 0]])
    plate_tc = np.array([[0, 0], [0, 1], [1, 1], [1, 0]])
    half = config.floor_size_m / 2
    rep = config.floor_size_m / config.floor_tile_m
    floor = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    floor_tc = np.array([[0, rep], [rep, rep], [rep, 0], [0, 0]])
    span = 2 * max(px, py)
    assets = {
        "top.png": _render.texture_png(
            config.seed, config.top_texture_px, "body", span / config.top_texture_px
        ),
        "floor.png": _render.texture_png(
            config.seed,
            config.floor_texture_px,
            "background",
            config.floor_tile_m / config.floor_texture_px,
        ),
    }
    tread_w = config.width_m - config.track_width_m  # tread width, so centre lines = track
    tread_h = 0.42 * H
    chassis_h = H - 0.004
    settings = mjcf_render_settings(
        config.width, config.height, config.near_m, config.far_m, config.antialias_samples
    )
    xml = f"""
<mujoco model="rvr_twin">
  <compiler angle="degree" inertiafromgeom="false"/>
  <option gravity="0 0 0"><flag contact="disable"/></option>
  {settings}
  <asset>
    {_render.mjcf_textured_mesh("top", plate, [[0, 1, 2], [0, 2, 3]], plate_tc)}
    {_render.mjcf_textured_mesh("floor", floor, [[0, 1, 2], [0, 2, 3]], floor_tc)}
    <material name="chassis" rgba="0.12 0.12 0.13 1" specular="0" shininess="0"/>
    <material name="tread" rgba="0.05 0.05 0.05 1" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    {mjcf_sun(False)}
    {mjcf_camera(T_W_cam, config.fovy_deg)}
    <geom name="floor" type="mesh" mesh="floor" material="floor" pos="0 0 0"
          contype="0" conaffinity="0"/>
    <body name="rvr" pos="0 0 0">
      <inertial pos="0 0 {H / 2:.9g}" mass="1.6" diaginertia="0.01 0.01 0.01"/>
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="chassis" type="box" material="chassis" contype="0" conaffinity="0"
            size="{0.5 * L:.9g} {0.5 * config.track_width_m - 0.002:.9g} {0.5 * chassis_h:.9g}"
            pos="0 0 {0.5 * chassis_h + 0.001:.9g}"/>
      <geom name="tread_left" type="box" material="tread" contype="0" conaffinity="0"
            size="{0.5 * L:.9g} {0.5 * tread_w:.9g} {0.5 * tread_h:.9g}"
            pos="0 {0.5 * config.track_width_m:.9g} {0.5 * tread_h + 0.001:.9g}"/>
      <geom name="tread_right" type="box" material="tread" contype="0" conaffinity="0"
            size="{0.5 * L:.9g} {0.5 * tread_w:.9g} {0.5 * tread_h:.9g}"
            pos="0 {-0.5 * config.track_width_m:.9g} {0.5 * tread_h + 0.001:.9g}"/>
      <geom name="top" type="mesh" mesh="top" material="top" pos="0 0 {H:.9g}"
            contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""
    return xml, assets


class RVRTwin(_render.RenderedWorld):
    """The RVR+ twin: ``RGBDSource`` (``intrinsics``, ``capture``, ``close``) and ``Actuator``
    (``num_inputs = 2``, ``apply(u=[v m/s, w rad/s], dt)``, ``stop``).

    The renderer is created on the first capture, so kinematics-only use needs no GL.
    Ground truth (NumPy float64; ``Pose`` holding NumPy arrays): ``pose_2d``, ``T_W_B``,
    ``T_cam_W``, ``body_pose_cam``, ``relative_pose``, ``top_plate_corners``,
    ``top_plate_points``, ``project_points``, ``in_view``.
    """

    num_inputs = 2

    def __init__(self, config: RVRTwinConfig | None = None) -> None:
        self.config = config = config if config is not None else RVRTwinConfig()
        self._intrinsics = config.intrinsics()
        self.T_W_cam = config.camera_pose_world()
        self.T_cam_W = inverse_np(self.T_W_cam)
        xml, assets = build_mjcf(config)
        self._load_model(mujoco.MjModel.from_xml_string(xml, assets), "rvr")
        self.reset()

    # ---- RGBDSource / Actuator -------------------------------------------------------------
    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def reset(self, pose_2d: np.ndarray | None = None, seed: int | None = None) -> np.ndarray:
        """Time, frame counter and noise streams back to the start; pose (x m, y m, theta rad)
        = ``pose_2d`` (default 0). ``seed`` varies the noise streams. -> pose (3,)."""
        s = 0 if seed is None else int(seed)
        self._rng = np.random.default_rng([int(self.config.seed), s, 0xDE97])
        self._vel_rng = np.random.default_rng([int(self.config.seed), s, 0x7E1])
        self._time = 0.0
        self._frame_index = 0
        self.last_u = np.zeros(2)
        self.set_pose_2d(np.zeros(3) if pose_2d is None else pose_2d)
        return self.pose_2d

    def set_pose_2d(self, pose: np.ndarray) -> None:
        """Teleport to (x m, y m, theta rad)."""
        pose = np.asarray(pose, np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose must be a finite (3,) (x, y, theta), got {pose!r}")
        self.data.qpos[:] = pose
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def apply(self, u: np.ndarray, dt: float | None = None) -> None:
        """Drive with u = (v m/s, w rad/s) for dt seconds (default ``config.dt_s``)."""
        u = np.asarray(u, np.float64)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"u must be a finite (2,) [v m/s, w rad/s], got {u!r}")
        dt = self.config.dt_s if dt is None else float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be positive, got {dt}")
        if self.config.velocity_noise_rel > 0:
            u = u * (1 + self.config.velocity_noise_rel * self._vel_rng.standard_normal(2))
        self.last_u = u.copy()
        twist = body_velocity(u, self.config)
        self.data.qpos[:] = se2.integrate(self.data.qpos, twist, dt)
        self._time += dt
        self.data.time = self._time
        mujoco.mj_forward(self.model, self.data)

    def stop(self) -> None:
        """The kinematic twin holds no velocity between calls: stopping only records zero."""
        self.last_u = np.zeros(2)

    def capture(self, noisy: bool = True) -> RGBDFrame:
        """Render now: RGB and metric z-depth (the config's depth noise unless noisy=False)."""
        return self._render_frame(self._time, noisy)

    # ---- ground truth ----------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self._time

    @property
    def pose_2d(self) -> np.ndarray:
        """(3,) (x m, y m, theta rad) of B in W, a copy."""
        return self.data.qpos.copy()

    def T_W_B(self) -> Pose:
        """B in W now, from MuJoCo's body pose (xmat, xpos)."""
        return Pose(
            self.data.xmat[self.body_id].reshape(3, 3).copy(), self.data.xpos[self.body_id].copy()
        )

    def body_pose_cam(self) -> Pose:
        """T_cam_B now: p_cam = R p_B + t."""
        return compose_np(self.T_cam_W, self.T_W_B())

    @staticmethod
    def relative_pose(current: Pose, reference: Pose) -> Pose:
        """(R, t) with p_k = R p_0 + t for body points in camera coordinates:
        T_cam_B(k) ∘ T_cam_B(0)^-1."""
        return compose_np(current, inverse_np(reference))

    def top_plate_corners(self) -> np.ndarray:
        """(4, 3) corners of the textured top plate in B, metres."""
        px, py = 0.48 * self.config.length_m, 0.46 * self.config.width_m
        h = self.config.height_m
        return np.array([[px, py, h], [-px, py, h], [-px, -py, h], [px, -py, h]])

    def top_plate_points(self, n: int, seed: int = 0) -> np.ndarray:
        """(n, 3) body-fixed points uniform on the top plate, in B, metres."""
        c = self.top_plate_corners()
        r = np.random.default_rng([int(seed), 0x70F]).random((n, 2))
        x = c[2, 0] + r[:, 0] * (c[0, 0] - c[2, 0])
        y = c[2, 1] + r[:, 1] * (c[0, 1] - c[2, 1])
        return np.stack([x, y, np.full(n, self.config.height_m)], axis=1)

    def project_points(
        self, points_body: np.ndarray, T_cam_B: Pose | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """points_body: (N, 3) in B -> (uv (N, 2) pixels, z (N,) metres) at T_cam_B (or now)."""
        R, t = as_numpy(self.body_pose_cam() if T_cam_B is None else T_cam_B)
        pc = np.asarray(points_body, np.float64) @ R.T + t
        k = self._intrinsics
        uv = project_points(pc, k.fx, k.fy, k.cx, k.cy)
        return uv, pc[:, 2]

    def in_view(self, margin_px: float = 0.0) -> bool:
        """True when the whole top plate projects inside the image (with ``margin_px``)."""
        uv, z = self.project_points(self.top_plate_corners())
        k = self._intrinsics
        return bool(
            np.all(z > 0)
            and np.all(uv >= margin_px)
            and np.all(uv[:, 0] <= k.width - 1 - margin_px)
            and np.all(uv[:, 1] <= k.height - 1 - margin_px)
        )
