"""The serial-chain world: MuJoCo physics, RGB-D and link-id rendering, ground truth.

Configuration, frames, sign conventions and actuation: ``kpservo.sim.chain``.
"""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.geometry.pinhole import project_points  # noqa: E402
from kpservo.geometry.se3 import Pose, as_numpy, compose_np, inverse_np  # noqa: E402
from kpservo.rgbd import Intrinsics, RGBDFrame  # noqa: E402
from kpservo.sim import chain_mjcf  # noqa: E402
from kpservo.sim import render as _render  # noqa: E402
from kpservo.sim.chain import (  # noqa: E402
    ChainConfig,
    arm_rrr,
    camera_pose,
    forward_kinematics,
    link_corners,
    view_violation,
    workspace_points,
)

# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ChainRender:
    """One rendering of a chain world.

    Attributes:
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 metres z-depth through the depth model (0 = no reading).
        link_ids: (H, W) int32: −1 background, i for link i (0 = base); exact rasterisation
            (no anti-aliasing), registered to ``rgb``.
    """

    rgb: np.ndarray
    depth: np.ndarray
    link_ids: np.ndarray


class ChainWorld(_render.RenderedWorld):
    """A serial chain on a fixed base seen by one RGB-D camera (``kpservo.sim.chain``).

    ``reset(q)``, ``step(u, dt)`` (joint velocities), ``render()`` (RGB, depth, link ids),
    ``capture()`` (an ``RGBDFrame``); ground truth in the camera frame: ``link_poses()``,
    ``joint_values()``, ``joint_axes_cam()``, ``link_corners_cam()``. Renderers start on the
    first frame, so kinematics-only use needs no GL context. Raises ValueError at construction
    when the chain leaves the view over its joint ranges.
    """

    def __init__(self, config: ChainConfig | None = None) -> None:
        self.config = config = config if config is not None else arm_rrr()
        pts = workspace_points(config)
        why = view_violation(config, pts)
        if why is not None:
            raise ValueError(f"{config.name}: {why}")
        self.T_W_cam = camera_pose(config, pts)
        self.T_cam_W = inverse_np(self.T_W_cam)
        self.T_W_L0 = config.base_pose()
        self._intrinsics = config.intrinsics()
        xml, assets = chain_mjcf.build_mjcf(config, self.T_W_cam, self.T_W_L0)
        self._load_model(mujoco.MjModel.from_xml_string(xml, assets), "link0")
        self.num_inputs = n = config.num_joints
        body = mujoco.mjtObj.mjOBJ_BODY
        self.link_body_ids = np.array(
            [mujoco.mj_name2id(self.model, body, f"link{i}") for i in range(n + 1)]
        )
        body_to_link = np.full(self.model.nbody, -1)
        body_to_link[self.link_body_ids] = np.arange(n + 1)
        self._geom_link = body_to_link[self.model.geom_bodyid]  # (ngeom,) −1 = background
        self.joint_range = np.asarray(self.model.jnt_range, float).copy()  # (n, 2)
        self._seg_renderer: _render.RGBDRenderer | None = None
        self.reset()

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    # ---- state -----------------------------------------------------------------------------

    def reset(self, q: np.ndarray | None = None, seed: int | None = None) -> np.ndarray:
        """Reset time, frame counter and depth-noise stream (from ``seed``, default 0) and
        teleport to joint values q (n,) (default 0) at rest. -> q (n,)."""
        mujoco.mj_resetData(self.model, self.data)
        self._rng = np.random.default_rng([int(self.config.seed), int(seed or 0), 0xDE97])
        self._frame_index = 0
        self.set_joint_values(np.zeros(self.num_inputs) if q is None else q)
        return self.joint_values()

    def set_joint_values(self, q: np.ndarray) -> None:
        """Teleport to q (n,) (rad / m) with zero velocity; q must lie in the joint ranges."""
        self._teleport(q, self.joint_range, "one value a joint, rad or m")

    def joint_values(self) -> np.ndarray:
        """(n,) joint values now (rad for revolute, m for prismatic), a copy."""
        return self.data.qpos.copy()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def step(self, u: np.ndarray, dt: float | None = None) -> np.ndarray:
        """Hold joint velocities u (n,) (rad/s, m/s) for dt seconds (default ``config.dt_s``,
        a whole number of physics steps). -> q (n,) after."""
        u = np.asarray(u, float)
        if u.shape != (self.num_inputs,) or not np.all(np.isfinite(u)):
            raise ValueError(f"u must be a finite ({self.num_inputs},) vector, got {u!r}")
        dt = self.config.dt_s if dt is None else float(dt)
        h = self.model.opt.timestep
        k = round(dt / h)
        if k < 1 or abs(k * h - dt) > 1e-9 * max(1.0, dt):
            raise ValueError(f"dt={dt} s is not a whole number of physics timesteps ({h} s)")
        self.data.ctrl[:] = u
        for _ in range(k):
            if self.config.velocity_mode == "kinematic":
                self.data.qvel[:] = u
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        return self.joint_values()

    apply = step  # the Actuator protocol's name

    def stop(self) -> None:
        self.data.ctrl[:] = 0.0
        self.data.qvel[:] = 0.0

    # ---- rendering -------------------------------------------------------------------------

    def capture(self, noisy: bool = True) -> RGBDFrame:
        """RGB and metric z-depth now (through the depth model unless ``noisy=False``)."""
        return self._render_frame(float(self.data.time), noisy)

    def link_ids(self) -> np.ndarray:
        """(H, W) int32 link per pixel now: −1 background, i for link i (0 = base)."""
        if self._seg_renderer is None:
            self._seg_renderer = _render.RGBDRenderer(
                self.model, self.config.width, self.config.height, samples=0
            )
        geom = self._seg_renderer.render_segmentation(self.data, self.camera_id)
        return np.where(geom >= 0, self._geom_link[np.maximum(geom, 0)], -1).astype(np.int32)

    def render(self, noisy: bool = True) -> ChainRender:
        """RGB, depth (depth model unless ``noisy=False``) and link ids of the current state."""
        frame = self.capture(noisy)
        return ChainRender(frame.rgb, frame.depth, self.link_ids())

    def close(self) -> None:
        super().close()
        if self._seg_renderer is not None:
            self._seg_renderer.close()
            self._seg_renderer = None

    # ---- ground truth (camera frame, NumPy float64) -----------------------------------------

    def link_poses(self) -> list[Pose]:
        """[T_cam_Li for i = 0..n] now, from MuJoCo's body poses: p_cam = R p_Li + t."""
        out = []
        for b in self.link_body_ids:
            T_W = Pose(self.data.xmat[b].reshape(3, 3).copy(), self.data.xpos[b].copy())
            out.append(compose_np(self.T_cam_W, T_W))
        return out

    def link_poses_from_q(self, q: np.ndarray) -> list[Pose]:
        """[T_cam_Li] at joint values q by ``forward_kinematics`` (no MuJoCo)."""
        return forward_kinematics(self.config, q, compose_np(self.T_cam_W, self.T_W_L0))

    def joint_axes_cam(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint axes now, camera frame: (directions (n, 3) unit, the +axis of the module
        docstring; points (n, 3) metres, the joint's position, on the line for revolute)."""
        poses = self.link_poses()
        dirs, points = [], []
        for i in range(1, self.num_inputs + 1):
            R, t = as_numpy(poses[i - 1])
            dirs.append(R @ self.config.axis(i))
            points.append(as_numpy(poses[i])[1])
        return np.array(dirs), np.array(points)

    def link_corners_cam(self) -> np.ndarray:
        """(n+1, 8, 3) box corners of every link now, camera frame, metres."""
        return link_corners(self.config, self.link_poses())

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixels (u, v)."""
        K = self._intrinsics
        return project_points(np.asarray(points_cam, float), K.fx, K.fy, K.cx, K.cy)
