"""Open3D's hybrid RGB-D odometry as a second anchor beside the plain keypoint baseline.

``open3d.pipelines.odometry.compute_rgbd_odometry`` with ``RGBDOdometryJacobianFromHybridTerm``
(photometric and depth residuals, coarse-to-fine; Steinbrücker et al. 2011, Park et al. 2017)
between frame 0 and each frame k: the same pairs the app evaluates. Dense and keypoint-free, it
fails differently from the keypoint pipelines, so agreement with it is evidence about the
reference poses rather than about one way of matching.

open3d is an optional dependency (the ``bench`` extra): ``import_open3d`` says why it is missing
instead of raising, and nothing here imports it at module level.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kpservo.pipeline.relpose.config import Open3DConf
from kpservo.pipeline.relpose.estimator import colour_to_depth_motion
from kpservo.rgbd import Intrinsics, RGBDFrame
from kpservo.vision.camera import DepthRegistration


def import_open3d():
    """-> (the open3d module, None), or (None, the reason it cannot be imported)."""
    try:
        import open3d
    except (ImportError, OSError) as e:  # not installed, or a shared library it needs is missing
        why = f"{type(e).__name__}: {e}"
        return None, f"open3d cannot be imported ({why}); the bench extra installs it"
    return open3d, None


@dataclasses.dataclass
class Open3DOdometry:
    """Hybrid RGB-D odometry of frames 1..T-1 against frame 0.

    Attributes:
        o3d: the open3d module (``import_open3d``).
        intrinsics: of the images the odometry sees (the colour grid the depth lies on).
        conf: the app's ``open3d`` settings.
        min_depth, max_depth: metres; readings outside are ignored (the app's depth range).
        registration: depth -> colour registration applied first (identity: the folder's
            depth taken as registered); its baseline b turns the result into the depth
            camera's motion, as ``Estimator.run`` does.
        depth_intrinsics: of the raw depth maps (needed by a non-identity registration).
    """

    o3d: object
    intrinsics: Intrinsics
    conf: Open3DConf
    min_depth: float = 0.3
    max_depth: float = 4.0
    registration: DepthRegistration = dataclasses.field(default_factory=DepthRegistration)
    depth_intrinsics: Intrinsics | None = None

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_depth < self.max_depth):
            raise ValueError(f"need 0 <= min_depth < max_depth, got {self.min_depth}, "
                             f"{self.max_depth}")  # fmt: skip
        if self.conf.depth_diff_max <= 0 or not self.conf.iterations:
            raise ValueError(f"open3d: need depth_diff_max > 0 and iterations, got {self.conf}")
        if any(int(n) < 1 for n in self.conf.iterations):
            raise ValueError(f"open3d.iterations must be >= 1 each, got {self.conf.iterations}")

    def rgbd_image(self, rgb: np.ndarray, depth: np.ndarray):
        """rgb (H, W, 3) uint8, depth (H, W) float32 metres (0/NaN none) -> Open3D RGBDImage
        (intensity + depth, both float; depth beyond max_depth dropped)."""
        o3d = self.o3d
        z = np.nan_to_num(np.asarray(depth, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb, dtype=np.uint8)),
            o3d.geometry.Image(np.ascontiguousarray(z)),
            depth_scale=1.0,  # already metres
            depth_trunc=float(self.max_depth),
            convert_rgb_to_intensity=True,
        )

    def prepare(self, frame: RGBDFrame):
        depth = frame.depth
        if not self.registration.is_identity:
            depth = self.registration.warp_depth(depth, self.depth_intrinsics or self.intrinsics)
        return self.rgbd_image(frame.rgb, depth)

    def pair(self, source, target, init: np.ndarray) -> tuple[np.ndarray, bool]:
        """Two prepared frames -> (T (4, 4) float64 mapping source-camera points to
        target-camera points, ok). init: (4, 4) the start."""
        o3d = self.o3d
        odo = o3d.pipelines.odometry
        i = self.intrinsics
        pinhole = o3d.camera.PinholeCameraIntrinsic(i.width, i.height, i.fx, i.fy, i.cx, i.cy)
        option = odo.OdometryOption(
            o3d.utility.IntVector([int(n) for n in self.conf.iterations]),
            depth_diff_max=float(self.conf.depth_diff_max),
            depth_min=float(self.min_depth),
            depth_max=float(self.max_depth),
        )
        ok, T, _info = odo.compute_rgbd_odometry(
            source, target, pinhole, np.asarray(init, np.float64),
            odo.RGBDOdometryJacobianFromHybridTerm(), option,
        )  # fmt: skip
        T = np.asarray(T, np.float64)
        ok = bool(ok) and bool(np.all(np.isfinite(T)))
        return (T if ok else np.eye(4)), ok

    def run(self, frames: list[RGBDFrame]) -> list[dict]:
        """Poses of frames[k] relative to frames[0] -> per-frame dicts as ``Estimator.run``'s
        (``T``, ``ok``; ``num_inliers`` / ``num_matches`` are -1: a dense method has none)."""
        self.o3d.utility.set_verbosity_level(self.o3d.utility.VerbosityLevel.Error)
        prep = [self.prepare(f) for f in frames]
        out = [dict(T=np.eye(4), num_inliers=-1, num_matches=-1, ok=True, chained=False)]
        for k in range(1, len(frames)):
            last = out[k - 1]
            init = last["T"] if self.conf.init_from_previous and last["ok"] else np.eye(4)
            T, ok = self.pair(prep[0], prep[k], init)
            out.append(dict(T=T, num_inliers=-1, num_matches=-1, ok=ok, chained=False))
        b = self.registration.colour_centre
        return [dict(r, T=colour_to_depth_motion(r["T"], b)) for r in out]
