"""Sub-pixel polygon corners from a binary mask (test helper, NumPy + OpenCV only)."""

from __future__ import annotations

import cv2
import numpy as np


def _inside(poly: np.ndarray, p: np.ndarray) -> bool:
    return cv2.pointPolygonTest(poly.astype(np.float32), (float(p[0]), float(p[1])), False) > 0


def measure_corners(mask: np.ndarray, predicted: np.ndarray, margin_px: float = 4.0) -> np.ndarray:
    """Corners of the polygon rasterised in ``mask`` (pixel centres at integers), located
    near ``predicted`` (K, 2) corners (used only to pick which edge is which).

    For each edge, normal profiles of the mask are integrated (the area under a step is its
    position: unbiased for a rasterised edge when averaged over sub-pixel phases), a line is
    fitted through the crossings by total least squares, and neighbouring lines are
    intersected. Returns (K, 2) measured corners.
    """
    h, w = mask.shape
    k = len(predicted)
    lines = []
    for i in range(k):
        a, b = predicted[i], predicted[(i + 1) % k]
        length = float(np.linalg.norm(b - a))
        d = (b - a) / length
        n = np.array([-d[1], d[0]])
        mid = 0.5 * (a + b)
        if _inside(predicted, mid + 1.5 * n):  # make n point outward
            n = -n
        s = np.arange(-4.0, 4.0, 0.02) + 0.01
        pts = []
        for t in np.arange(margin_px, length - margin_px, 0.5):
            p = a + t * d
            q = p[None, :] + s[:, None] * n[None, :]
            ui = np.rint(q[:, 0]).astype(int)
            vi = np.rint(q[:, 1]).astype(int)
            if ui.min() < 0 or vi.min() < 0 or ui.max() >= w or vi.max() >= h:
                continue
            m = mask[vi, ui].astype(float)
            cross = -4.0 + m.sum() * 0.02  # inside for s < cross
            pts.append(p + cross * n)
        pts = np.asarray(pts)
        c = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - c)
        lines.append((c, vt[0]))  # point, direction
    corners = []
    for i in range(k):
        (c1, d1), (c2, d2) = lines[i - 1], lines[i]
        # c1 + s d1 = c2 + r d2
        A = np.stack([d1, -d2], axis=1)
        sr = np.linalg.solve(A, c2 - c1)
        corners.append(c1 + sr[0] * d1)
    return np.asarray(corners)
