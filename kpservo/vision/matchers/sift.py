"""SIFT + FLANN + Lowe's ratio test (paper Sec. III-A: ratio 0.85, OpenCV FLANN)."""

from __future__ import annotations

import cv2
import numpy as np

from kpservo.vision.matchers.protocol import (
    Features,
    MatcherBase,
    Matches,
    detect_opencv,
)

# FLANN kd-tree parameters as in the OpenCV feature-matching tutorial (FLANN_INDEX_KDTREE = 1).
_FLANN_INDEX_KDTREE = 1


class SiftMatcher(MatcherBase):
    """SIFT detector/descriptor; FLANN (or brute-force) 2-NN search and Lowe's ratio test.

    Args:
        max_features: keep the strongest this many (0 = all).
        ratio: Lowe's ratio; a match is kept if d1 < ratio · d2 (paper: 0.85).
        mutual: also require the match to be the nearest neighbour in the other direction.
        index: ``"flann"`` (kd-trees, approximate, paper) or ``"bf"`` (exact L2).
        flann_trees, flann_checks: FLANN kd-tree count and leaf checks.
        contrast_threshold: SIFT's DoG contrast threshold (OpenCV default 0.04).
        seed: seeds OpenCV's RNG before each FLANN search (randomised kd-trees), so that the same
            inputs give the same matches.
    """

    name = "sift"

    def __init__(
        self,
        max_features: int = 0,
        ratio: float | None = 0.85,
        mutual: bool = False,
        index: str = "flann",
        flann_trees: int = 5,
        flann_checks: int = 50,
        contrast_threshold: float = 0.04,
        seed: int = 0,
    ) -> None:
        if index not in ("flann", "bf"):
            raise ValueError(f"index must be 'flann' or 'bf', got {index!r}")
        if ratio is not None and not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        self.max_features = int(max_features)
        self.ratio = ratio
        self.mutual = bool(mutual)
        self.index = index
        self.flann_trees = int(flann_trees)
        self.flann_checks = int(flann_checks)
        self.seed = int(seed)
        self._sift = cv2.SIFT_create(
            nfeatures=self.max_features, contrastThreshold=contrast_threshold
        )

    def detect(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        return detect_opencv(self._sift, image, mask, np.float32)

    def _knn(self, d0: np.ndarray, d1: np.ndarray, k: int):
        if self.index == "bf":
            return cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=k)
        cv2.setRNGSeed(self.seed)
        flann = cv2.FlannBasedMatcher(
            {"algorithm": _FLANN_INDEX_KDTREE, "trees": self.flann_trees},
            {"checks": self.flann_checks},
        )
        return flann.knnMatch(d0, d1, k=k)

    def match_features(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return Matches.empty()
        k = 2 if len(f1) >= 2 else 1
        knn = self._knn(f0.desc, f1.desc, k)
        idx0, idx1, dist = [], [], []
        for row in knn:
            if len(row) == 0:
                continue
            best = row[0]
            if self.ratio is not None:
                # With a single candidate there is no second neighbour to test against: the
                # ratio test cannot vouch for the match, so it is dropped.
                if len(row) < 2 or not best.distance < self.ratio * row[1].distance:
                    continue
            idx0.append(best.queryIdx)
            idx1.append(best.trainIdx)
            dist.append(best.distance)
        if not idx0:
            return Matches.empty()
        idx0 = np.array(idx0, np.int64)
        idx1 = np.array(idx1, np.int64)
        dist = np.array(dist, np.float32)
        if self.mutual:
            back = self._knn(f1.desc, f0.desc, 1)
            nn10 = np.array([r[0].trainIdx if r else -1 for r in back], np.int64)
            keep = nn10[idx1] == idx0
            idx0, idx1, dist = idx0[keep], idx1[keep], dist[keep]
        # One feature of image 1 may be claimed by several of image 0: keep the closest.
        idx0, idx1, dist = _unique_by_best(idx0, idx1, dist)
        return Matches.from_indices(f0, f1, idx0, idx1, 1.0 / (1.0 + dist))


def _unique_by_best(idx0: np.ndarray, idx1: np.ndarray, dist: np.ndarray):
    """Keep, for each idx1, only the pair with the smallest distance."""
    order = np.lexsort((dist, idx1))
    idx0, idx1, dist = idx0[order], idx1[order], dist[order]
    first = np.ones(len(idx1), bool)
    first[1:] = idx1[1:] != idx1[:-1]
    idx0, idx1, dist = idx0[first], idx1[first], dist[first]
    order = np.argsort(idx0, kind="stable")
    return idx0[order], idx1[order], dist[order]
