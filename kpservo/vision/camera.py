"""Pinhole camera: intrinsics, projection, back-projection, and the RGB-D frame type.

Camera frame is OpenCV's: x right, y down, z forward. Pixels ``(u, v)`` = (column, row) with
pixel centres at integers. Depth is float32 metres; 0 or NaN means no reading.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (no distortion).

    Attributes:
        fx, fy: focal lengths, pixels.
        cx, cy: principal point, pixels (pixel centres at integers).
        width, height: image size, pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (self.width > 0 and self.height > 0):
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @staticmethod
    def from_K(K: np.ndarray, width: int, height: int) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got {K.shape}")
        return Intrinsics(
            float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height)
        )

    def as_array(self) -> np.ndarray:
        """(4,) float32 ``[fx, fy, cx, cy]`` for jitted code."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float32)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera resized to ``width × height`` (centres at integers)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            int(width),
            int(height),
        )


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


def project(points: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """points: (N, 3) metres, camera frame -> (N, 2) pixels (u, v). z must be > 0."""
    points = np.asarray(points, dtype=np.float64)
    z = points[:, 2]
    return np.stack(
        [intr.fx * points[:, 0] / z + intr.cx, intr.fy * points[:, 1] / z + intr.cy], axis=1
    )


def back_project(
    uv: np.ndarray, depth: np.ndarray, intr: Intrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """uv: (N, 2) pixels, depth: (N,) metres -> (points (N, 3) float32, valid (N,) bool).

    Invalid where depth is 0, NaN, inf or negative; invalid points are returned as 0.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(z) & (z > 0) & np.all(np.isfinite(uv), axis=1)
    zs = np.where(valid, z, 0.0)
    u = np.where(valid, uv[:, 0], 0.0)
    v = np.where(valid, uv[:, 1], 0.0)
    x = (u - intr.cx) / intr.fx * zs
    y = (v - intr.cy) / intr.fy * zs
    return np.stack([x, y, zs], axis=1).astype(np.float32), valid
