"""Per-frame matcher protocol: detect features in one image, match two feature sets.

Matching is re-identification between two arbitrary images (paper Sec. II-B): no temporal
prior. Every matcher returns empty results, never an error, for empty or textureless images.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class Features:
    """Keypoints and descriptors of one image.

    Attributes:
        kpts: (N, 2) float32 pixels (u, v), pixel centres at integers.
        desc: (N, D) descriptors (float32 for SIFT/XFeat, uint8 bit strings for ORB).
        scores: (N,) float32 detector response (higher is stronger).
        image_size: (width, height) of the image they came from, pixels.
    """

    kpts: np.ndarray
    desc: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        n = self.kpts.shape[0]
        if self.kpts.shape != (n, 2):
            raise ValueError(f"kpts must be (N, 2), got {self.kpts.shape}")
        if self.desc.shape[0] != n or self.scores.shape != (n,):
            raise ValueError(
                f"desc {self.desc.shape} / scores {self.scores.shape} do not match {n} kpts"
            )

    def __len__(self) -> int:
        return int(self.kpts.shape[0])

    def subset(self, keep: np.ndarray) -> Features:
        """Features at ``keep`` (bool mask (N,) or indices)."""
        return Features(self.kpts[keep], self.desc[keep], self.scores[keep], self.image_size)

    @staticmethod
    def empty(image_size: tuple[int, int], dim: int, dtype=np.float32) -> Features:
        return Features(
            np.zeros((0, 2), np.float32),
            np.zeros((0, dim), dtype),
            np.zeros(0, np.float32),
            image_size,
        )


@dataclasses.dataclass(frozen=True)
class Matches:
    """Correspondences between features0 and features1.

    Attributes:
        idx0, idx1: (M,) int64 indices into features0 / features1 (each index at most once).
        kpts0, kpts1: (M, 2) float32 pixels in image 0 / image 1.
        scores: (M,) float32 match confidence, higher is better (matcher specific).
    """

    idx0: np.ndarray
    idx1: np.ndarray
    kpts0: np.ndarray
    kpts1: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.idx0.shape[0])

    @staticmethod
    def empty() -> Matches:
        z = np.zeros(0, np.int64)
        return Matches(
            z,
            z.copy(),
            np.zeros((0, 2), np.float32),
            np.zeros((0, 2), np.float32),
            np.zeros(0, np.float32),
        )

    @staticmethod
    def from_indices(
        f0: Features, f1: Features, idx0: np.ndarray, idx1: np.ndarray, scores: np.ndarray
    ) -> Matches:
        idx0 = np.asarray(idx0, np.int64)
        idx1 = np.asarray(idx1, np.int64)
        return Matches(idx0, idx1, f0.kpts[idx0], f1.kpts[idx1], np.asarray(scores, np.float32))

    def subset(self, keep: np.ndarray) -> Matches:
        return Matches(
            self.idx0[keep],
            self.idx1[keep],
            self.kpts0[keep],
            self.kpts1[keep],
            self.scores[keep],
        )


@runtime_checkable
class Matcher(Protocol):
    """Anything that detects features in one image and matches two feature sets."""

    name: str

    def detect(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        """image: (H, W, 3) uint8 RGB or (H, W) uint8 grey; mask: (H, W) bool, detections
        kept only where True (None = whole image)."""
        raise NotImplementedError

    def match_features(self, f0: Features, f1: Features) -> Matches:
        raise NotImplementedError

    def match(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        mask0: np.ndarray | None = None,
        mask1: np.ndarray | None = None,
    ) -> Matches:
        return self.match_features(self.detect(image0, mask0), self.detect(image1, mask1))


class MatcherBase(Matcher):
    """Shared plumbing: ``match`` = ``detect`` twice + ``match_features`` (the protocol's own
    ``match``); subclasses implement ``detect`` and ``match_features``."""

    name = "base"


def detect_opencv(detector, image: np.ndarray, mask: np.ndarray | None, desc_dtype) -> Features:
    """Features of an OpenCV ``Feature2D`` (SIFT, ORB): detect and describe once, keep what
    lies in ``mask``. Descriptors are cast to ``desc_dtype`` (float32 for L2, uint8 for
    Hamming); OpenCV keypoint coordinates already use integer pixel centres."""
    gray = to_gray(image)
    h, w = gray.shape
    mask = check_mask(mask, (h, w))
    cv_mask = None if mask is None else mask.astype(np.uint8) * 255
    kps, desc = detector.detectAndCompute(gray, cv_mask)
    if desc is None or len(kps) == 0:
        return Features.empty((w, h), detector.descriptorSize(), desc_dtype)
    kpts = np.array([k.pt for k in kps], np.float32)
    scores = np.array([k.response for k in kps], np.float32)
    f = Features(kpts, desc.astype(desc_dtype), scores, (w, h))
    return f.subset(mask_keep(kpts, mask))


# ---- helpers shared by the implementations ----


def check_image(image: np.ndarray) -> np.ndarray:
    """Validate an RGB or grey uint8 image; returns it unchanged."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"image is empty: {image.shape}")
    return image


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB or (H, W) uint8 -> (H, W) uint8 grey."""
    image = check_image(image)
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def check_mask(mask: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    """None or an (H, W) mask -> None or (H, W) bool."""
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.shape != tuple(shape):
        raise ValueError(f"mask must be {tuple(shape)}, got {mask.shape}")
    return mask.astype(bool)


def mask_keep(kpts: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """(N,) bool: keypoints whose nearest pixel lies inside ``mask`` (all True if None)."""
    if mask is None:
        return np.ones(kpts.shape[0], bool)
    h, w = mask.shape
    j = np.clip(np.floor(kpts[:, 0] + 0.5).astype(np.int64), 0, w - 1)
    i = np.clip(np.floor(kpts[:, 1] + 0.5).astype(np.int64), 0, h - 1)
    return mask[i, j]


def mutual_nearest(
    dist: np.ndarray, *, ratio: float | None = None, max_dist: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours in a distance matrix, optionally with Lowe's ratio test.

    dist: (N0, N1) distances (smaller = more similar). Returns (idx0, idx1, d) of pairs that are
    each other's nearest neighbour, pass ``d_best < ratio · d_second`` (Lowe 2004, Sec. 7.1)
    when ``ratio`` is set and ``d <= max_dist`` when that is set.
    """
    n0, n1 = dist.shape
    if n0 == 0 or n1 == 0:
        z = np.zeros(0, np.int64)
        return z, z.copy(), np.zeros(0, np.float32)
    nn01 = np.argmin(dist, axis=1)
    nn10 = np.argmin(dist, axis=0)
    idx0 = np.arange(n0)
    keep = nn10[nn01] == idx0
    d = dist[idx0, nn01]
    if ratio is not None and n1 >= 2:
        second = np.partition(dist, 1, axis=1)[:, 1]
        keep &= d < ratio * second
    if max_dist is not None:
        keep &= d <= max_dist
    return idx0[keep].astype(np.int64), nn01[keep].astype(np.int64), d[keep].astype(np.float32)
