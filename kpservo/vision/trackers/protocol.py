"""Temporal tracker protocol: follow given keypoints through consecutive frames.

Tracking (paper Sec. II-B) exploits that points move little between frames; the tracker is
given points once (``reset``) and reports where they went in each new frame (``step``). A
point that is lost stays lost: ``visible`` turns False and its ``uv`` keeps the last reliable
position (never NaN), so shapes stay fixed for batching.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Protocol, runtime_checkable

import numpy as np


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Tracks of N points over T frames.

    Attributes:
        uv: (T, N, 2) float32 pixels (u, v); frame 0 holds the seeds.
        visible: (T, N) bool, the paper's o_ik; False once a point is lost.
    """

    uv: np.ndarray
    visible: np.ndarray

    def __post_init__(self) -> None:
        t, n = self.visible.shape
        if self.uv.shape != (t, n, 2):
            raise ValueError(f"uv must be {(t, n, 2)}, got {self.uv.shape}")

    @property
    def num_frames(self) -> int:
        return int(self.uv.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.uv.shape[1])


@runtime_checkable
class Tracker(Protocol):
    """A temporal keypoint tracker."""

    name: str

    def reset(self, image: np.ndarray, uv: np.ndarray) -> None:
        """Start tracking ``uv`` ((N, 2) pixels) from ``image`` ((H, W, 3) uint8 RGB)."""
        ...

    def step(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next frame -> (uv (N, 2) float32 pixels, visible (N,) bool)."""
        ...

    def track(self, images: Iterable[np.ndarray], uv0: np.ndarray) -> Tracks:
        """Whole sequence (first image holds the seeds ``uv0``) -> Tracks."""
        ...


def track_by_steps(tracker: Tracker, images: Iterable[np.ndarray], uv0: np.ndarray) -> Tracks:
    """``Tracker.track`` built from ``reset`` and ``step`` (for online trackers)."""
    it = iter(images)
    try:
        first = next(it)
    except StopIteration:
        raise ValueError("track needs at least one image") from None
    uv0 = check_points(uv0)
    tracker.reset(first, uv0)
    uvs = [uv0.astype(np.float32)]
    vis = [np.ones(uv0.shape[0], bool)]
    for img in it:
        uv, v = tracker.step(img)
        uvs.append(uv)
        vis.append(v)
    return Tracks(np.stack(uvs), np.stack(vis))


def check_points(uv: np.ndarray) -> np.ndarray:
    """Validate seeds: (N, 2) finite -> float32."""
    uv = np.asarray(uv)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"points must be (N, 2), got {uv.shape}")
    if not np.all(np.isfinite(uv)):
        raise ValueError("points must be finite")
    return uv.astype(np.float32)
