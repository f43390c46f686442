"""ORB + brute-force Hamming matching (mutual nearest neighbours, optional ratio test)."""

from __future__ import annotations

import cv2
import numpy as np

from kpservo.vision.matchers.protocol import (
    Features,
    MatcherBase,
    Matches,
    detect_opencv,
    mutual_nearest,
)


class OrbMatcher(MatcherBase):
    """ORB (oriented FAST + rotated BRIEF), Hamming distance.

    Args:
        max_features: ORB's ``nfeatures``.
        ratio: Lowe's ratio on Hamming distances (None = off).
        max_distance: reject matches with Hamming distance above this (bits of 256).
        fast_threshold: FAST corner threshold (OpenCV default 20).
    """

    name = "orb"

    def __init__(
        self,
        max_features: int = 2000,
        ratio: float | None = 0.9,
        max_distance: int = 64,
        fast_threshold: int = 20,
    ) -> None:
        self.max_features = int(max_features)
        self.ratio = ratio
        self.max_distance = int(max_distance)
        self._orb = cv2.ORB_create(nfeatures=self.max_features, fastThreshold=fast_threshold)

    def detect(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        return detect_opencv(self._orb, image, mask, np.uint8)

    def match_features(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return Matches.empty()
        dist = hamming_matrix(f0.desc, f1.desc)
        idx0, idx1, d = mutual_nearest(dist, ratio=self.ratio, max_dist=float(self.max_distance))
        return Matches.from_indices(f0, f1, idx0, idx1, 1.0 - d / 256.0)


def hamming_matrix(d0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """(N0, B) and (N1, B) uint8 bit strings -> (N0, N1) float32 Hamming distances (exact).

    Unpacked bits turn the XOR-popcount into two matrix products: |a ⊕ b| = a·(1−b) + (1−a)·b.
    """
    b0 = np.unpackbits(d0, axis=1).astype(np.float32)
    b1 = np.unpackbits(d1, axis=1).astype(np.float32)
    return b0 @ (1.0 - b1).T + (1.0 - b0) @ b1.T
