"""Rotated references (paper Sec. II-A, "Handling non-rotation-invariant descriptors").

M rotated copies of the reference image I_0, θ_j = j·360°/M about the object centre, are
prepared once; features are detected in each, mapped back into I_0 by the inverse rotation and
snapped to the nearest original I_0 keypoint within ``snap_px`` (unsnapped ones are dropped),
so every reference speaks in the identities of I_0's keypoints. Per frame, the frame's features
are matched against each rotated reference and the one with most 2-D RANSAC inliers wins.

The per-reference score is a 2-D RANSAC (OpenCV ``findHomography`` / ``estimateAffinePartial2D``
/ ``findFundamentalMat``) between the rotated reference and the frame, so that selection needs
no depth. The 3-D RANSAC-Kabsch on the chosen matches runs downstream, where depth is at hand.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from scipy.spatial import cKDTree

from kpservo.vision.matchers.protocol import Features, MatcherBase, Matches, check_mask

RANSAC_MODELS = ("homography", "similarity", "fundamental")


def rotation_about(center: tuple[float, float], angle_deg: float) -> np.ndarray:
    """(2, 3) affine that rotates image content by ``angle_deg`` (counter-clockwise as seen on
    screen, i.e. with y pointing down) about ``center`` (u, v) pixels."""
    return cv2.getRotationMatrix2D((float(center[0]), float(center[1])), float(angle_deg), 1.0)


def apply_affine(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """A: (2, 3), uv: (N, 2) -> (N, 2) float32."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    return (uv @ A[:, :2].T + A[:, 2]).astype(np.float32)


def invert_affine(A: np.ndarray) -> np.ndarray:
    return cv2.invertAffineTransform(A)


def ransac_inliers_2d(
    p0: np.ndarray,
    p1: np.ndarray,
    *,
    model: str = "homography",
    threshold_px: float = 3.0,
    confidence: float = 0.999,
    max_iters: int = 2000,
) -> np.ndarray:
    """2-D RANSAC inliers of p0 ↔ p1 ((N, 2) pixels) -> (N,) bool (all False when it fails or
    N is below the model's minimum: 4 homography, 2 similarity, 8 fundamental)."""
    if model not in RANSAC_MODELS:
        raise ValueError(f"unknown 2-D model {model!r}; use one of {RANSAC_MODELS}")
    n = len(p0)
    need = {"homography": 4, "similarity": 2, "fundamental": 8}[model]
    if n < need:
        return np.zeros(n, bool)
    a = np.ascontiguousarray(p0, np.float32).reshape(-1, 1, 2)
    b = np.ascontiguousarray(p1, np.float32).reshape(-1, 1, 2)
    # OpenCV's RANSAC draws from a fixed-seed RNG, so results are reproducible.
    if model == "homography":
        _, mask = cv2.findHomography(
            a, b, cv2.RANSAC, threshold_px, maxIters=max_iters, confidence=confidence
        )
    elif model == "similarity":
        _, mask = cv2.estimateAffinePartial2D(
            a,
            b,
            method=cv2.RANSAC,
            ransacReprojThreshold=threshold_px,
            maxIters=max_iters,
            confidence=confidence,
        )
    else:
        _, mask = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, threshold_px, confidence, max_iters)
    if mask is None:
        return np.zeros(n, bool)
    return mask.reshape(-1).astype(bool)


@dataclasses.dataclass(frozen=True)
class RotatedReference:
    """Features of one rotated copy, in I_0 identities.

    Attributes:
        angle_deg: rotation θ_j.
        A: (2, 3) affine I_0 pixels -> rotated-canvas pixels.
        features: detections in the rotated canvas that snapped to an I_0 keypoint.
        ref_index: (K,) int64, the I_0 keypoint each of them snapped to (unique).
    """

    angle_deg: float
    A: np.ndarray
    features: Features
    ref_index: np.ndarray


@dataclasses.dataclass(frozen=True)
class RotRefResult:
    """One frame matched against the rotated references.

    Attributes:
        matches: matches of the best reference; ``idx0``/``kpts0`` are I_0 keypoint indices /
            positions, ``idx1``/``kpts1`` index the frame's features.
        inliers: (M,) bool, the best reference's 2-D RANSAC inliers among ``matches``.
        best: index j of the chosen reference; ``angle_deg`` its θ_j.
        inliers_per_ref: (num_refs,) int, inlier count of every reference.
        frame_features: the frame's detections.
    """

    matches: Matches
    inliers: np.ndarray
    best: int
    angle_deg: float
    inliers_per_ref: np.ndarray
    frame_features: Features

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


class RotRefMatcher:
    """Wrap a matcher with M rotated references of I_0.

    Args:
        matcher: any per-frame matcher (detect / match_features).
        num_refs: M; references at θ_j = j·360°/M (paper: 12, 30° apart).
        snap_px: a back-rotated detection joins the nearest I_0 keypoint within this, pixels.
        ransac_model: 2-D model that scores a reference (see module docstring).
        ransac_threshold_px: 2-D RANSAC inlier threshold, pixels.
        expand_canvas: rotate onto a canvas large enough to hold the whole rotated image
            (nothing is cut off at the corners); else keep the original size.
    """

    def __init__(
        self,
        matcher: MatcherBase,
        num_refs: int = 12,
        snap_px: float = 3.0,
        ransac_model: str = "homography",
        ransac_threshold_px: float = 3.0,
        expand_canvas: bool = True,
    ) -> None:
        if num_refs < 1:
            raise ValueError(f"num_refs must be >= 1, got {num_refs}")
        if ransac_model not in RANSAC_MODELS:
            raise ValueError(f"unknown 2-D model {ransac_model!r}; use one of {RANSAC_MODELS}")
        self.matcher = matcher
        self.num_refs = int(num_refs)
        self.snap_px = float(snap_px)
        self.ransac_model = ransac_model
        self.ransac_threshold_px = float(ransac_threshold_px)
        self.expand_canvas = bool(expand_canvas)
        self.name = f"{getattr(matcher, 'name', 'matcher')}+rotref{self.num_refs}"
        self.reference: Features | None = None
        self.references: list[RotatedReference] = []
        self.center: tuple[float, float] | None = None

    def set_reference(
        self,
        image: np.ndarray,
        mask: np.ndarray | None = None,
        center: tuple[float, float] | None = None,
    ) -> Features:
        """Prepare the M references from I_0.

        image: (H, W, 3) uint8; mask: (H, W) bool region of the object (None = whole image);
        center: rotation centre (u, v) pixels; None = centroid of ``mask`` (or image centre).
        Returns the I_0 features (the identities every match refers to).
        """
        h, w = image.shape[:2]
        mask = check_mask(mask, (h, w))
        if center is None:
            if mask is not None and mask.any():
                ii, jj = np.nonzero(mask)
                center = (float(jj.mean()), float(ii.mean()))
            else:
                center = ((w - 1) / 2.0, (h - 1) / 2.0)
        self.center = (float(center[0]), float(center[1]))
        base = self.matcher.detect(image, mask)
        self.reference = base
        tree = cKDTree(base.kpts) if len(base) else None
        full = np.ones((h, w), np.uint8) if mask is None else mask.astype(np.uint8)
        self.references = []
        for j in range(self.num_refs):
            angle = j * 360.0 / self.num_refs
            if j == 0:
                ref = RotatedReference(
                    0.0,
                    np.array([[1.0, 0, 0], [0, 1.0, 0]]),
                    base,
                    np.arange(len(base), dtype=np.int64),
                )
                self.references.append(ref)
                continue
            A, size = self._canvas(self.center, angle, w, h)
            rot = cv2.warpAffine(
                image,
                A,
                size,
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            # Keep detections off the canvas' black border: its edge is an artificial feature.
            rmask = cv2.warpAffine(full, A, size, flags=cv2.INTER_NEAREST, borderValue=0)
            rmask = cv2.erode(rmask, np.ones((5, 5), np.uint8)).astype(bool)
            f = self.matcher.detect(rot, rmask)
            if len(f) == 0 or tree is None:
                self.references.append(
                    RotatedReference(
                        angle, A, f.subset(np.zeros(0, np.int64)), np.zeros(0, np.int64)
                    )
                )
                continue
            back = apply_affine(invert_affine(A), f.kpts)
            dist, nn = tree.query(back, k=1, distance_upper_bound=self.snap_px)
            ok = np.isfinite(dist)
            # Several detections may snap to one I_0 keypoint: the nearest keeps the identity.
            order = np.lexsort((dist[ok], nn[ok]))
            cand = np.flatnonzero(ok)[order]
            nn_sorted = nn[cand]
            first = np.ones(len(cand), bool)
            first[1:] = nn_sorted[1:] != nn_sorted[:-1]
            keep = np.sort(cand[first])
            self.references.append(
                RotatedReference(angle, A, f.subset(keep), nn[keep].astype(np.int64))
            )
        return base

    def _canvas(self, center, angle, w, h):
        A = rotation_about(center, angle)
        if not self.expand_canvas:
            return A, (w, h)
        corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)
        rc = apply_affine(A, corners)
        lo = np.floor(rc.min(axis=0))
        hi = np.ceil(rc.max(axis=0))
        A = A.copy()
        A[:, 2] -= lo
        size = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
        return A, size

    def match(self, image: np.ndarray, mask: np.ndarray | None = None) -> RotRefResult:
        """Match one frame (H, W, 3) uint8 (optional (H, W) bool mask) against all references."""
        if self.reference is None:
            raise RuntimeError("RotRefMatcher.match called before set_reference")
        frame = self.matcher.detect(image, mask)
        return self.match_features(frame)

    def match_features(self, frame: Features) -> RotRefResult:
        """As ``match``, for already detected frame features."""
        if self.reference is None:
            raise RuntimeError("RotRefMatcher.match called before set_reference")
        counts = np.zeros(self.num_refs, np.int64)
        best = (-1, Matches.empty(), np.zeros(0, bool))
        for j, ref in enumerate(self.references):
            m = self.matcher.match_features(ref.features, frame)
            if len(m) == 0:
                continue
            inl = ransac_inliers_2d(
                m.kpts0, m.kpts1, model=self.ransac_model, threshold_px=self.ransac_threshold_px
            )
            counts[j] = int(inl.sum())
            if best[0] < 0 or counts[j] > counts[best[0]]:
                ids = ref.ref_index[m.idx0]
                mm = Matches(ids, m.idx1, self.reference.kpts[ids], m.kpts1, m.scores)
                best = (j, mm, inl)
        j = max(best[0], 0)
        return RotRefResult(
            best[1],
            best[2],
            j,
            self.references[j].angle_deg if self.references else 0.0,
            counts,
            frame,
        )
