"""Pyramidal Lucas–Kanade (Bouguet's OpenCV implementation) with a forward–backward check.

Forward–backward error (Kalal et al., ICPR 2010): track k→k+1, then the result back k+1→k;
a point whose round trip misses its start by more than ``fb_threshold`` pixels is lost.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from kpservo.vision.matchers.protocol import to_gray
from kpservo.vision.trackers.protocol import Tracks, check_points, track_by_steps


class LKTracker:
    """Frame-to-frame pyramidal LK.

    Args:
        win_size: LK window, pixels (square).
        max_level: pyramid levels above the base (0 = single level).
        fb_threshold: forward–backward round-trip error above which a point is lost, pixels.
        max_iters, eps: LK stopping criteria per level.
        min_eig_threshold: OpenCV's minimum eigenvalue test (textureless windows are lost).
        border: points closer than this to the image border are lost, pixels.
    """

    name = "lk"

    def __init__(
        self,
        win_size: int = 21,
        max_level: int = 3,
        fb_threshold: float = 1.0,
        max_iters: int = 30,
        eps: float = 0.01,
        min_eig_threshold: float = 1e-4,
        border: float = 2.0,
    ) -> None:
        if win_size < 3:
            raise ValueError(f"win_size must be >= 3, got {win_size}")
        if not fb_threshold > 0:
            raise ValueError(f"fb_threshold must be positive, got {fb_threshold}")
        self.win_size = int(win_size)
        self.max_level = int(max_level)
        self.fb_threshold = float(fb_threshold)
        self.criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(max_iters), eps)
        self.min_eig_threshold = float(min_eig_threshold)
        self.border = float(border)
        self._prev: np.ndarray | None = None
        self._uv: np.ndarray | None = None
        self._vis: np.ndarray | None = None

    def _lk(self, a: np.ndarray, b: np.ndarray, p: np.ndarray):
        q, st, _ = cv2.calcOpticalFlowPyrLK(
            a,
            b,
            p.reshape(-1, 1, 2),
            None,
            winSize=(self.win_size, self.win_size),
            maxLevel=self.max_level,
            criteria=self.criteria,
            minEigThreshold=self.min_eig_threshold,
        )
        return q.reshape(-1, 2), st.reshape(-1).astype(bool)

    def reset(self, image: np.ndarray, uv: np.ndarray) -> None:
        self._prev = to_gray(image)
        self._uv = check_points(uv).copy()
        self._vis = np.ones(self._uv.shape[0], bool)

    def step(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._prev is None:
            raise RuntimeError("LKTracker.step called before reset")
        cur = to_gray(image)
        if cur.shape != self._prev.shape:
            raise ValueError(f"frame size changed from {self._prev.shape} to {cur.shape}")
        alive = np.flatnonzero(self._vis)
        if alive.size:
            p0 = self._uv[alive]
            p1, st1 = self._lk(self._prev, cur, p0)
            pb, st2 = self._lk(cur, self._prev, p1)
            fb = np.linalg.norm(pb - p0, axis=1)
            h, w = cur.shape
            b = self.border
            inside = (
                (p1[:, 0] >= b) & (p1[:, 0] <= w - 1 - b) & (p1[:, 1] >= b) & (p1[:, 1] <= h - 1 - b)
            )
            ok = st1 & st2 & np.isfinite(fb) & (fb <= self.fb_threshold) & inside
            self._uv[alive[ok]] = p1[ok]
            self._vis[alive[~ok]] = False
        self._prev = cur
        return self._uv.copy(), self._vis.copy()

    def track(self, images: Iterable[np.ndarray], uv0: np.ndarray) -> Tracks:
        return track_by_steps(self, images, uv0)


def seed_points(
    image: np.ndarray,
    max_points: int = 300,
    *,
    mask: np.ndarray | None = None,
    quality: float = 0.01,
    min_distance: float = 7.0,
    block_size: int = 7,
) -> np.ndarray:
    """Shi–Tomasi corners to track -> (N, 2) float32 pixels (N ≤ max_points, 0 if textureless)."""
    gray = to_gray(image)
    cv_mask = None
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != gray.shape:
            raise ValueError(f"mask must be {gray.shape}, got {mask.shape}")
        cv_mask = mask.astype(np.uint8) * 255
    pts = cv2.goodFeaturesToTrack(
        gray, max_points, quality, min_distance, mask=cv_mask, blockSize=block_size
    )
    if pts is None:
        return np.zeros((0, 2), np.float32)
    return pts.reshape(-1, 2).astype(np.float32)
