"""RGB-D data types shared by every shell part: intrinsics, the frame, the timeout, the codec.

The one home of these conventions (sources, sims, recordings, trackers and loops all import them
from here; this module needs NumPy only, so sims and drivers load it without OpenCV):

- Camera frame is OpenCV's: x right, y down, z forward. Pixels ``(u, v)`` = (column, row) with
  pixel centres at integers.
- Depth is float32 metres; 0 or NaN means no reading. On disk and on the wire it is uint16
  millimetres (``depth_to_mm`` / ``mm_to_depth``), 0 = no reading.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kpservo.lens import Distortion, distort_points, undistort_points

DEPTH_SCALE_M = 0.001  # one uint16 depth count = 1 mm (OAK-D, 7-Scenes, our recordings)
MAX_DEPTH_M = 65.535  # the largest uint16 millimetre value; farther is stored as 0 (no reading)


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Camera intrinsics: the pinhole K and the lens (``kpservo.lens``; none by default).

    Pixels ``(u, v)`` of images and keypoints are raw: what the camera records, through its
    lens. ``undistort_points`` turns them into the ideal pinhole pixels of the same rays (same
    K), which is what back-projection and the pinhole pose fits use; ``distort_points`` goes
    back. With no distortion both return their input, and every path is today's pinhole.

    Attributes:
        fx, fy: focal lengths, pixels.
        cx, cy: principal point, pixels (pixel centres at integers).
        width, height: image size, pixels.
        distortion: the lens model and its OpenCV-order coefficients (``Distortion``; a dict
            of its fields, as ``dataclasses.asdict`` and JSON give it, or None is taken too).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: Distortion = Distortion()

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (self.width > 0 and self.height > 0):
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not isinstance(self.distortion, Distortion):
            object.__setattr__(self, "distortion", Distortion.coerce(self.distortion))

    @property
    def is_pinhole(self) -> bool:
        """True when there is no lens distortion."""
        return self.distortion.is_identity

    def pinhole(self) -> Intrinsics:
        """The same K without the lens model."""
        return dataclasses.replace(self, distortion=Distortion())

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) raw pixels -> (N, 2) float64 ideal pinhole pixels (same K); NaN where the lens
        has no ray (``kpservo.lens.undistort_points``)."""
        return undistort_points(uv, self)

    def distort_points(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) ideal pinhole pixels -> (N, 2) float64 raw pixels (``kpservo.lens``)."""
        return distort_points(uv, self)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @staticmethod
    def from_K(
        K: np.ndarray, width: int, height: int, distortion: Distortion | None = None
    ) -> Intrinsics:
        """From a (3, 3) camera matrix (its skew is ignored), the image size and the lens."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got {K.shape}")
        return Intrinsics(
            float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height),
            Distortion.coerce(distortion),
        )  # fmt: skip

    def as_array(self) -> np.ndarray:
        """(4,) float32 ``[fx, fy, cx, cy]`` for jitted code: the pinhole K only, so pixels fed
        with it must be undistorted ones (``undistort_points``)."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float32)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera resized to ``width × height`` (centres at integers).
        The lens coefficients act on normalised coordinates, so they stay as they are."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            int(width),
            int(height),
            self.distortion,
        )


class SourceTimeout(TimeoutError):
    """No frame arrived within the source's timeout: transient, the loop may try again.

    Sources raise this (not a bare ``RuntimeError``) for a missed frame so that a servo loop
    can tell a dropped frame, which it rides out with the robot stopped, from a source that
    is gone, which ends the run.
    """


@dataclasses.dataclass(frozen=True)
class RGBDFrame:
    """One RGB-D capture.

    Attributes:
        rgb: (H, W, 3) uint8, RGB order.
        depth: (H, W) float32 metres, 0 or NaN = no reading; aligned to ``rgb``.
        intrinsics: of the colour camera (depth is aligned to it).
        timestamp: seconds, monotonic clock of the source.
        index: frame counter of the source (0-based).
    """

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    timestamp: float
    index: int = 0

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.rgb.shape != (h, w, 3) or self.rgb.dtype != np.uint8:
            raise ValueError(
                f"rgb must be ({h}, {w}, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}"
            )
        if self.depth.shape != (h, w):
            raise ValueError(f"depth must be ({h}, {w}), got {self.depth.shape}")


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> (H, W) uint16 millimetres; 0/NaN/inf/negative/too far -> 0."""
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0) & (d <= MAX_DEPTH_M)
    return np.where(ok, np.rint(np.where(ok, d, 0.0) / DEPTH_SCALE_M), 0).astype(np.uint16)


def mm_to_depth(raw: np.ndarray, scale_m: float = DEPTH_SCALE_M) -> np.ndarray:
    """(H, W) raw depth counts (uint16 millimetres by default) -> (H, W) float32 metres.

    ``scale_m`` is metres per count; 0 stays 0 (no reading).
    """
    return (np.asarray(raw).astype(np.float32) * np.float32(scale_m)).astype(np.float32)
