"""A simulated depth camera looking at a still textured plane: the scene of a depth calibration.

``StillPlaneCamera`` is an :class:`~kpservo.pipeline.protocols.RGBDSource` (``intrinsics``,
``capture``, ``close``): MuJoCo renders a textured square plane (the world's z = 0 plane) seen
by a camera ``distance_m`` from its centre, tilted by ``tilt_deg``, and every capture applies
the depth-noise model (``sim.render.DepthNoise``, usually the stereo kind) to the clean depth.
The scene is rendered once; the noise is drawn per frame, the stereo kind's static field once
per camera (``seed``), as a real camera's would be. Optional extras make the calibration's
robustness testable: a textured box standing on the plane (``post``: depth edges, so flying
pixels) and a drift of the plane along its normal (``drift_m_per_frame``: a moving scene,
which the calibration must refuse).

The true depth at the principal point is ``distance_m`` (the optical axis meets the plane at
its centre), so the scale bias is measurable against it.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from kpservo.rgbd import Intrinsics, RGBDFrame
from kpservo.sim import render as _render
from kpservo.sim.camera import (
    camera_pose_in_plane,
    intrinsics_from_fovy,
    mjcf_camera,
    mjcf_render_settings,
    mjcf_sun,
)


class StillPlaneCamera:
    """A depth camera in front of a still textured plane (see the module docstring).

    Args:
        noise: the depth-noise model; its ``focal_px`` is replaced by this camera's fx.
        width, height: image size, pixels.
        fovy_deg: vertical field of view (MuJoCo pinhole, ``sim.camera.intrinsics_from_fovy``).
        distance_m: camera centre to the plane centre, along the optical axis.
        tilt_deg: angle between the optical axis and the plane normal.
        seed: texture, the static depth field and the per-frame noise.
        post: put a textured box (about a sixth of the view wide, a quarter of the distance
            tall) on the plane off-centre, so the depth has edges and flying pixels.
        drift_m_per_frame: move the plane along its normal by this much every capture.
    """

    def __init__(
        self,
        noise: _render.DepthNoise,
        *,
        width: int = 640,
        height: int = 400,
        fovy_deg: float = 35.0,
        distance_m: float = 1.0,
        tilt_deg: float = 0.0,
        seed: int = 0,
        post: bool = False,
        drift_m_per_frame: float = 0.0,
    ) -> None:
        if width < 32 or height < 32:
            raise ValueError(f"image {width}x{height} too small (>= 32x32)")
        if not 0 < fovy_deg < 170:
            raise ValueError(f"fovy_deg must lie in (0, 170), got {fovy_deg}")
        if not 0.1 <= distance_m <= 8.0:
            raise ValueError(f"distance_m must lie in [0.1, 8] m, got {distance_m}")
        if not 0 <= tilt_deg <= 60:
            raise ValueError(f"tilt_deg must lie in [0, 60], got {tilt_deg}")
        if not math.isfinite(drift_m_per_frame):
            raise ValueError(f"drift_m_per_frame must be finite, got {drift_m_per_frame}")
        self._intrinsics = intrinsics_from_fovy(width, height, fovy_deg)
        self.noise = dataclasses.replace(noise, focal_px=self._intrinsics.fx)
        self.distance_m = float(distance_m)
        self.drift_m_per_frame = float(drift_m_per_frame)
        T_W_cam = camera_pose_in_plane(math.radians(tilt_deg), 0.0, 0.0, distance_m)
        # Large enough to fill the view at any allowed tilt (the far edge runs away fast).
        half = 8.0 * distance_m
        tile = 0.25 * distance_m  # texture repeat: a 512 px tile per quarter metre at 1 m
        rep = 2 * half / tile
        verts = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
        tc = np.array([[0, rep], [rep, rep], [rep, 0], [0, 0]])
        assets = {"plane.png": _render.texture_png(seed, 512, "body", tile / 512)}
        ph = 0.25 * distance_m  # post height
        pw = distance_m * math.tan(math.radians(fovy_deg) / 2) / 3  # post half-width
        post_geom = (
            f'<geom name="post" type="box" size="{pw:.6g} {pw:.6g} {ph / 2:.6g}" '
            f'pos="{1.2 * pw:.6g} {1.2 * pw:.6g} {ph / 2:.6g}" material="plane"/>'
            if post
            else ""
        )
        near, far = 0.05 * distance_m, 20.0 * distance_m
        xml = f"""
<mujoco model="still_plane">
  {mjcf_render_settings(width, height, near, far, samples=0)}
  <asset>
    {_render.mjcf_textured_mesh("plane", verts, [[0, 1, 2], [0, 2, 3]], tc)}
  </asset>
  <worldbody>
    {mjcf_sun(False)}
    {mjcf_camera(T_W_cam, fovy_deg)}
    <body name="plane">
      <joint name="drift" type="slide" axis="0 0 1"/>
      <geom name="plane" type="mesh" mesh="plane" material="plane" contype="0" conaffinity="0"/>
      {post_geom}
    </body>
  </worldbody>
</mujoco>
"""
        self.model = mujoco.MjModel.from_xml_string(xml, assets)
        self.data = mujoco.MjData(self.model)
        self._camera_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "cam")
        self._renderer: _render.RGBDRenderer | None = None
        self._clean: tuple | None = None
        self._static = _render.static_depth_field(self.noise, (height, width), seed)
        self._rng = np.random.default_rng([int(seed), 0xCA1])
        self._index = 0

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def clean(self) -> tuple:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres) of the scene now, without noise."""
        if self._renderer is None:
            self._renderer = _render.RGBDRenderer(
                self.model, self._intrinsics.width, self._intrinsics.height, samples=0
            )
        if self._clean is None or self.drift_m_per_frame != 0.0:
            # the plane moves toward the camera (its normal points at it): -drift along z_W
            self.data.qpos[0] = -self.drift_m_per_frame * self._index
            mujoco.mj_forward(self.model, self.data)
            self._clean = self._renderer.render(self.data, self._camera_id)
        return self._clean

    def capture(self) -> RGBDFrame:
        """The next frame: the clean render with this frame's depth noise."""
        rgb, depth = self.clean()
        noisy = _render.apply_depth_noise(depth, self.noise, self._rng, self._static)
        frame = RGBDFrame(rgb, noisy, self._intrinsics, 0.1 * self._index, self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> StillPlaneCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
