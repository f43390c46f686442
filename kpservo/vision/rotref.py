"""Rotated references (paper Sec. II-A, "Handling non-rotation-invariant descriptors").

M rotated copies of the reference image I_0, θ_j = j·360°/M about the object centre, are
prepared once; features are detected in each, mapped back into I_0 by the inverse rotation and
snapped to the nearest original I_0 keypoint within ``snap_px`` (unsnapped ones are dropped),
so every reference speaks in the identities of I_0's keypoints. Per frame, the frame's features
are detected once and the reference with most 2-D RANSAC inliers against them wins.

The per-reference score is a 2-D RANSAC (OpenCV ``findHomography`` / ``estimateAffinePartial2D``
/ ``findFundamentalMat``) between the rotated reference and the frame, so that selection needs
no depth. The 3-D RANSAC-Kabsch on the chosen matches runs downstream, where depth is at hand.

Search (``search="pruned"``, the default): a RANSAC on a wrong reference, nine outliers in ten,
runs its full 2,000 iterations (~50 ms here), while the right one stops after a few dozen; an
exhaustive search spent ~90 % of its time proving wrong references wrong. Inliers are a subset
of matches, so a reference's match count bounds its inlier count. The pruned search matches all
M references first (one batched similarity product where the matcher offers ``match_stack``),
verifies them in decreasing count order, skips every reference whose count
cannot beat the best inlier count found so far, and caps the RANSAC of each later one at the
iterations that find a winning consensus (``need`` inliers among ``n`` matches) with
probability ``bound_confidence``. OpenCV's RANSAC draws its samples from a fixed-seed generator
and stops adaptively, so a capped run that finds such a consensus follows the uncapped run
sample for sample and returns the same inliers. One that falls short is not proof: its
minimal samples were clean but noisy, and later samples of the full run may still reach the
count (on the twin sequences a full run beat its capped prefix by up to 20 %, and in 5 of 646
capped runs crossed the count the prefix had missed, by at most 4 %). A capped run that reaches
``rerun_fraction`` of what it needed is therefore run again in full; only one that stays
below it is taken as beaten.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable

import cv2
import numpy as np
from scipy.spatial import cKDTree

from kpservo.vision.matchers.protocol import Features, MatcherBase, Matches, check_mask

RANSAC_MODELS = ("homography", "similarity", "fundamental")
# Points per minimal sample of each model's OpenCV RANSAC (FM_RANSAC uses the 7-point solver).
SAMPLE_SIZE = {"homography": 4, "similarity": 2, "fundamental": 7}
SEARCHES = ("pruned", "exhaustive")
DEFAULT_MAX_ITERS = 2000  # OpenCV's findHomography default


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


def ransac_iterations(
    confidence: float, inlier_ratio: float, sample_size: int, max_iters: int
) -> int:
    """RANSAC iterations that draw one all-inlier minimal sample with probability
    ``confidence`` when a fraction ``inlier_ratio`` of the points are inliers, at most
    ``max_iters``: OpenCV's ``RANSACUpdateNumIters`` (modules/calib3d/src/ptsetreg.cpp),
    N = log(1 − p) / log(1 − w^s), rounded."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    if sample_size < 1 or max_iters < 1:
        raise ValueError(f"sample_size and max_iters must be >= 1, got {sample_size}, {max_iters}")
    w = min(max(float(inlier_ratio), 0.0), 1.0)
    num = math.log(max(1.0 - confidence, sys.float_info.min))
    denom = 1.0 - w**sample_size
    if denom < sys.float_info.min:
        return 1  # every point an inlier: the first sample is the answer
    denom = math.log(denom)
    if denom >= 0 or -num >= max_iters * (-denom):
        return int(max_iters)
    return max(1, int(round(num / denom)))


def ransac_inliers_2d(
    p0: np.ndarray,
    p1: np.ndarray,
    *,
    model: str = "homography",
    threshold_px: float = 3.0,
    confidence: float = 0.999,
    max_iters: int = DEFAULT_MAX_ITERS,
) -> np.ndarray:
    """2-D RANSAC inliers of p0 ↔ p1 ((N, 2) pixels) -> (N,) bool (all False when it fails or
    N is below the model's minimum: 4 homography, 2 similarity, 8 fundamental)."""
    if model not in RANSAC_MODELS:
        raise ValueError(f"unknown 2-D model {model!r}; use one of {RANSAC_MODELS}")
    n = len(p0)
    if len(p1) != n:
        raise ValueError(f"p0 and p1 must have the same length, got {n} and {len(p1)}")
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
        inliers_per_ref: (num_refs,) int64, 2-D RANSAC inliers of every reference that was
            verified; -1 where the pruned search ruled a reference out by its match count.
            The pruned search's capped RANSACs may report fewer than a full run would for a
            reference that lost; the chosen one's count is exact.
        frame_features: the frame's detections.
        match_counts: (num_refs,) int64, the match counts that ordered and pruned the search
            (an upper bound on each reference's matches; exact for the exhaustive search).
    """

    matches: Matches
    inliers: np.ndarray
    best: int
    angle_deg: float
    inliers_per_ref: np.ndarray
    frame_features: Features
    match_counts: np.ndarray | None = None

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
        search: ``"pruned"`` (count matches of every reference, 2-D RANSAC only where the count
            can still win; see the module docstring) or ``"exhaustive"`` (a full RANSAC on
            every reference, the reference implementation).
        bound_confidence: pruned search: probability that a capped RANSAC finds a winning
            consensus that exists (the cap grows with log(1 − this)).
        rerun_fraction: pruned search: a capped RANSAC whose consensus reached this fraction
            of the count it needed to win is run again uncapped.
        max_iters: RANSAC iteration limit of a full run (OpenCV's default 2,000).
    """

    def __init__(
        self,
        matcher: MatcherBase,
        num_refs: int = 12,
        snap_px: float = 3.0,
        ransac_model: str = "homography",
        ransac_threshold_px: float = 3.0,
        expand_canvas: bool = True,
        search: str = "pruned",
        bound_confidence: float = 0.99999,
        rerun_fraction: float = 0.8,
        max_iters: int = DEFAULT_MAX_ITERS,
    ) -> None:
        if num_refs < 1:
            raise ValueError(f"num_refs must be >= 1, got {num_refs}")
        if ransac_model not in RANSAC_MODELS:
            raise ValueError(f"unknown 2-D model {ransac_model!r}; use one of {RANSAC_MODELS}")
        if search not in SEARCHES:
            raise ValueError(f"unknown search {search!r}; use one of {SEARCHES}")
        if not 0.0 < bound_confidence < 1.0:
            raise ValueError(f"bound_confidence must lie in (0, 1), got {bound_confidence}")
        if not 0.0 <= rerun_fraction <= 1.0:
            raise ValueError(f"rerun_fraction must lie in [0, 1], got {rerun_fraction}")
        if max_iters < 1:
            raise ValueError(f"max_iters must be >= 1, got {max_iters}")
        self.search = search
        self.rerun_fraction = float(rerun_fraction)
        self.bound_confidence = float(bound_confidence)
        self.max_iters = int(max_iters)
        self._stack = None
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
        prepare = getattr(self.matcher, "prepare_stack", None)
        self._stack = prepare([r.features for r in self.references]) if prepare else None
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
        if not isinstance(frame, Features):
            raise TypeError(f"frame must be Features, got {type(frame).__name__}")
        if self.search == "exhaustive":
            return self._match_exhaustive(frame)
        return self._match_pruned(frame)

    def score_references(self, frame: Features) -> tuple[np.ndarray, Callable[[int], Matches]]:
        """Match counts of every reference against ``frame`` -> ((num_refs,) int64 counts,
        each ``len(matcher.match_features(ref_j, frame))`` or an upper bound on it; a function
        j -> those matches). Batched through the matcher's ``match_stack`` when it offers one
        (one similarity product for all references; see ``XFeatMatcher.match_stack``);
        otherwise each reference is matched and counted exactly."""
        if self.reference is None:
            raise RuntimeError("RotRefMatcher.score_references called before set_reference")
        refs = self.references
        if self._stack is not None:
            sm = self.matcher.match_stack(self._stack, frame)
            counts = np.asarray(sm.counts, np.int64)
            if counts.shape != (self.num_refs,):
                raise ValueError(f"match_stack returned {counts.shape} counts, want "
                                 f"({self.num_refs},)")  # fmt: skip

            def matches_of(j: int) -> Matches:
                m = sm.matches(j, refs[j].features, frame)
                # a tied reference: its pairs may hold extras; the matcher decides
                return m if m is not None else self.matcher.match_features(refs[j].features, frame)

            return counts, matches_of
        formed = [self.matcher.match_features(r.features, frame) for r in refs]
        return np.array([len(m) for m in formed], np.int64), formed.__getitem__

    def _ransac(self, m: Matches, max_iters: int) -> np.ndarray:
        return ransac_inliers_2d(
            m.kpts0,
            m.kpts1,
            model=self.ransac_model,
            threshold_px=self.ransac_threshold_px,
            max_iters=max_iters,
        )

    def _result(self, j, m, inl, counts, match_counts, frame) -> RotRefResult:
        if j < 0:
            j, mm, inl = 0, Matches.empty(), np.zeros(0, bool)
        else:
            ids = self.references[j].ref_index[m.idx0]
            mm = Matches(ids, m.idx1, self.reference.kpts[ids], m.kpts1, m.scores)
        angle = self.references[j].angle_deg if self.references else 0.0
        return RotRefResult(mm, inl, j, angle, counts, frame, match_counts)

    def _match_exhaustive(self, frame: Features) -> RotRefResult:
        # The reference: every reference matched and verified by a full RANSAC; the first
        # (lowest j) of the largest inlier count wins.
        counts = np.zeros(self.num_refs, np.int64)
        sizes = np.zeros(self.num_refs, np.int64)
        best_j, best_m, best_inl = -1, None, None
        for j, ref in enumerate(self.references):
            m = self.matcher.match_features(ref.features, frame)
            sizes[j] = len(m)
            if len(m) == 0:
                continue
            inl = self._ransac(m, self.max_iters)
            counts[j] = int(inl.sum())
            if best_j < 0 or counts[j] > counts[best_j]:
                best_j, best_m, best_inl = j, m, inl
        return self._result(best_j, best_m, best_inl, counts, sizes, frame)

    def _match_pruned(self, frame: Features) -> RotRefResult:
        bounds, matches_of = self.score_references(frame)
        counts = np.full(self.num_refs, -1, np.int64)
        best_j, best_n, best_m, best_inl = -1, -1, None, None
        sample = SAMPLE_SIZE[self.ransac_model]
        # Decreasing count, ties by index: the likeliest winner first, so that its inlier
        # count prunes the rest.
        for j in np.lexsort((np.arange(self.num_refs), -bounds)):
            j = int(j)
            # A later reference must beat best_n; an earlier one (lower j) wins a tie.
            need = 0 if best_j < 0 else (best_n if j < best_j else best_n + 1)
            if bounds[j] == 0 or bounds[j] < need:
                continue
            m = matches_of(j)
            if len(m) == 0 or len(m) < need:
                continue
            if best_j < 0:
                iters = self.max_iters
            else:
                iters = ransac_iterations(
                    self.bound_confidence, need / len(m), sample, self.max_iters
                )
            inl = self._ransac(m, iters)
            n = int(inl.sum())
            if iters < self.max_iters and n < need and n >= self.rerun_fraction * need:
                inl = self._ransac(m, self.max_iters)  # a near miss: settle it in full
                n = int(inl.sum())
            counts[j] = n
            if best_j < 0 or n > best_n or (n == best_n and j < best_j):
                best_j, best_n, best_m, best_inl = j, n, m, inl
        return self._result(best_j, best_m, best_inl, counts, bounds, frame)
