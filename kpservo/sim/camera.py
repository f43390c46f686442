"""The simulated camera, in one place: fovy → intrinsics, camera placement, MJCF camera element,
and the lens (``LensWarp``: a pinhole rendering resampled into what a distorting lens records).

Every sim world (the T-shape, the RVR+ twin) and the MJX world build their camera from here.

Conventions: poses are OpenCV cameras (x right, y down, z forward; ``kpservo.rgbd``). MuJoCo's
camera has x right, y up and looks along −z, so its frame is the OpenCV one turned by π about
x: ``R_W_mjcam = R_W_cam @ diag(1, −1, −1)``. That conversion is written here only, in
``mjcf_camera``, as MJCF's ``xyaxes`` (MuJoCo's x and y axes in W).
"""

from __future__ import annotations

import math

import jax
import numpy as np

from kpservo.geometry import so3
from kpservo.geometry.se3 import Pose, as_numpy
from kpservo.lens import Distortion, undistortion_map
from kpservo.rgbd import Intrinsics

# An OpenCV camera looking straight down −z_W with x_cam = x_W (so y_cam = −y_W): the starting
# orientation that the placements below tilt and turn.
LOOK_DOWN = np.diag([1.0, -1.0, -1.0])


def intrinsics_from_fovy(
    width: int, height: int, fovy_deg: float, distortion: Distortion | None = None
) -> Intrinsics:
    """MuJoCo's pinhole for a ``width × height`` image with vertical field of view ``fovy_deg``:
    fy = (H/2)/tan(fovy/2), fx = fy (square pixels), principal point ((W−1)/2, (H−1)/2) (pixel
    centres at integers); with ``distortion``, the lens that ``LensWarp`` applies on top."""
    fy = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    return Intrinsics(
        fy, fy, (width - 1) / 2.0, (height - 1) / 2.0, width, height, Distortion.coerce(distortion)
    )


class LensWarp:
    """What a camera with ``intr``'s lens records, from MuJoCo's pinhole rendering (same K).

    Raw pixel p shows the ray of the ideal pixel ``undistort(p)``, so each output pixel samples
    the rendering there (``cv2.remap`` with the undistortion map, ``kpservo.lens.
    undistortion_map``): colour bilinearly, depth by nearest neighbour (never blended across
    an edge; it stays z of the surface on that ray, registered to the raw colour grid). A raw
    pixel whose ray falls outside the rendering (the corners under barrel distortion) or that
    the lens has no ray for is black with no depth reading (0). Maps are built once.
    """

    def __init__(self, intr: Intrinsics) -> None:
        map_u, map_v = undistortion_map(intr)
        none = ~(np.isfinite(map_u) & np.isfinite(map_v))
        # off the image by a few pixels: remap's constant border (well inside int range)
        map_u[none], map_v[none] = -16.0, -16.0
        self.intrinsics = intr
        self.map_u, self.map_v = map_u, map_v

    def __call__(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 and (H, W) float32 metres (pinhole) -> the same through the lens."""
        import cv2  # the batch path builds cameras without OpenCV

        h, w = self.map_u.shape
        if rgb.shape[:2] != (h, w) or depth.shape != (h, w):
            raise ValueError(f"LensWarp for {w}x{h} got {rgb.shape} and {depth.shape}")
        border = dict(borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out_rgb = cv2.remap(rgb, self.map_u, self.map_v, cv2.INTER_LINEAR, **border)
        out_depth = cv2.remap(
            np.asarray(depth, np.float32), self.map_u, self.map_v, cv2.INTER_NEAREST, **border
        )
        return out_rgb, out_depth


def camera_pose_in_plane(tilt, azimuth, yaw, distance) -> Pose:
    """T_W_cam (OpenCV camera) for a camera ``distance`` from the plane centre, looking at it.

    The untilted camera looks straight down (−z_W) with x_cam = x_W, y_cam = −y_W, turned by
    ``yaw`` about its axis; it is then tilted by ``tilt`` about the in-plane axis
    (−sin az, cos az, 0), which moves it toward the direction ``azimuth``. Radians, metres.
    NumPy float64 for Python/NumPy angles; JAX (traceable) for JAX angles.
    """
    if not isinstance(tilt, jax.Array):
        axis = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
        R_tilt = so3.axis_angle_matrix(axis / np.linalg.norm(axis), tilt)
        return Pose(R_tilt @ so3.rot_z(yaw) @ LOOK_DOWN, R_tilt @ np.array([0.0, 0.0, distance]))
    import jax.numpy as jnp

    axis = jnp.stack([-jnp.sin(azimuth), jnp.cos(azimuth), jnp.zeros_like(azimuth)])
    R_tilt = so3.axis_angle_matrix(axis, tilt)
    return Pose(
        R_tilt @ so3.rot_z(yaw) @ jnp.asarray(LOOK_DOWN), R_tilt @ jnp.array([0.0, 0.0, distance])
    )


def camera_pose_tilted_about_x(tilt: float, yaw: float, height: float) -> Pose:
    """T_W_cam (NumPy float64) of a camera ``height`` above W's origin looking at it, turned by
    ``yaw`` about its axis and tilted by ``tilt`` about W's x axis (radians, metres)."""
    R_tilt = so3.rot_x(tilt)
    return Pose(R_tilt @ so3.rot_z(yaw) @ LOOK_DOWN, R_tilt @ np.array([0.0, 0.0, height]))


def fmt_floats(a) -> str:
    """Numbers for an MJCF attribute: space-separated, 9 significant digits."""
    return " ".join(f"{float(x):.9g}" for x in np.ravel(a))


def mjcf_camera(T_W_cam: Pose, fovy_deg: float, name: str = "cam") -> str:
    """The MJCF ``<camera>`` element of an OpenCV camera at T_W_cam (the one place where
    MuJoCo's camera axes are written: x right, y up)."""
    R_wc, c = as_numpy(T_W_cam)
    xyaxes = np.concatenate([R_wc[:, 0], -R_wc[:, 1]])
    return (
        f'<camera name="{name}" pos="{fmt_floats(c)}" xyaxes="{fmt_floats(xyaxes)}" '
        f'fovy="{fovy_deg:.9g}"/>'
    )


def mjcf_render_settings(
    width: int, height: int, near_m: float, far_m: float, samples: int, shadow_px: int = 0
) -> str:
    """The MJCF ``<statistic>`` and ``<visual>`` blocks of an offscreen ``width × height``
    camera: clip planes (metres), MSAA samples, shadow map size (0 = no shadows), and a dim
    headlight so textures read the same at any camera pose."""
    return f"""<statistic extent="1" center="0 0 0"/>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <map znear="{near_m:.9g}" zfar="{far_m:.9g}"/>
    <quality shadowsize="{shadow_px}" offsamples="{samples}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.2 0.2 0.2" specular="0 0 0"/>
  </visual>"""


def mjcf_sun(castshadow: bool) -> str:
    """The worlds' one light: a directional sun straight down (the headlight adds the rest)."""
    shadow = "true" if castshadow else "false"
    return (
        '<light name="sun" directional="true" pos="0 0 3" dir="0 0 -1" '
        f'diffuse="0.45 0.45 0.45" specular="0 0 0" castshadow="{shadow}"/>'
    )
