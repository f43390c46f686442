"""Synthetic images with known geometry for the vision tests (helpers, no fixtures)."""

from __future__ import annotations

import cv2
import numpy as np


def texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """(h, w, 3) uint8 multi-scale value noise plus a few random discs: corners and blobs at
    every scale, nothing periodic (so no matcher can be fooled by repetition)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for s, a in ((48, 0.45), (12, 0.35), (4, 0.2)):
        n = rng.random((h // s + 3, w // s + 3, 3)).astype(np.float32)
        big = cv2.resize(n, ((w // s + 3) * s, (h // s + 3) * s), interpolation=cv2.INTER_CUBIC)
        img += a * big[s : s + h, s : s + w]
    img = np.clip(img * 255.0, 0, 255).astype(np.uint8)
    for _ in range(40):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        col = tuple(int(x) for x in rng.integers(0, 256, 3))
        cv2.circle(img, c, int(rng.integers(2, 9)), col, -1, lineType=cv2.LINE_AA)
    return img


def warp(img: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Warp by the 2×3 affine A (reflected borders, so no artificial black edge)."""
    h, w = img.shape[:2]
    return cv2.warpAffine(img, A, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def affine(angle_deg: float, center, shift=(0.0, 0.0), scale: float = 1.0) -> np.ndarray:
    A = cv2.getRotationMatrix2D((float(center[0]), float(center[1])), angle_deg, scale)
    A[:, 2] += np.asarray(shift, float)
    return A


def apply(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return np.asarray(uv, np.float64) @ A[:, :2].T + A[:, 2]
