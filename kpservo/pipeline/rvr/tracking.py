"""Pose of every frame relative to an identification's I_0: match to I_0 (``Reidentifier``),
then track the matched set S' (``PoseTracker``), re-acquiring when the tracks thin out."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from kpservo.pipeline.estimate import (
    REALTIME_ESTIMATOR,
    PoseEstimate,
    PoseEstimator,
    PoseEstimatorConfig,
)
from kpservo.pipeline.identification import DepthSamplingConfig, Identification
from kpservo.rgbd import RGBDFrame
from kpservo.vision.camera import frame_points
from kpservo.vision.matchers import CropMatcher, make_matcher
from kpservo.vision.trackers import make_tracker

REID_METHODS = ("sift", "orb", "xfeat", "xfeat+lighterglue", "xfeat+rotref", "sift+rotref")


class Reidentifier:
    """Matches frames to a fixed reference image I_0 (inside the body mask).

    Args:
        method: "sift", "orb", "xfeat", "xfeat+lighterglue", or "<base>+rotref" (the base
            wrapped in RotRefMatcher with ``num_refs`` rotated references; paper: XFeat, 12).
        reference: I_0 (H, W, 3) uint8. mask: (H, W) bool, the body in I_0.
        crop_margin_px: detect only around the masks (see CropMatcher); None = whole image.
        use_2d_inliers: "+rotref" only: keep the best reference's 2-D RANSAC inliers.
    """

    def __init__(
        self,
        method: str,
        reference: np.ndarray,
        mask: np.ndarray | None,
        *,
        num_refs: int = 12,
        crop_margin_px: int | None = 16,
        matcher_kwargs: dict | None = None,
        use_2d_inliers: bool = True,
    ) -> None:
        if method not in REID_METHODS:
            raise ValueError(f"unknown re-identification method {method!r}; use {REID_METHODS}")
        self.method = method
        self.use_2d_inliers = bool(use_2d_inliers)
        base_name, rotref = (method[: -len("+rotref")], True) if method.endswith("+rotref") else (
            method, False)  # fmt: skip
        base = make_matcher(base_name, **(matcher_kwargs or {}))
        if crop_margin_px is not None:
            base = CropMatcher(base, crop_margin_px)
        self.base = base
        self.rotref = None
        if rotref:
            from kpservo.vision.rotref import RotRefMatcher

            self.rotref = RotRefMatcher(base, num_refs=num_refs)
            self.ref_features = self.rotref.set_reference(reference, mask)
        else:
            self.ref_features = base.detect(reference, mask)

    def match(
        self, image: np.ndarray, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame -> (idx0 (M,) I_0 keypoint ids, kpts0 (M, 2), kpts1 (M, 2) pixels)."""
        if self.rotref is not None:
            res = self.rotref.match(image, mask)
            m = res.matches
            # Keep the chosen reference's 2-D RANSAC inliers: the plate is planar, so its
            # homography is exact, and XFeat's looser matches (a few px off) would otherwise
            # pass the 2 cm 3-D threshold and tilt the pose.
            if self.use_2d_inliers and res.inliers.sum() >= 3:
                m = m.subset(res.inliers)
        else:
            m = self.base.match_features(self.ref_features, self.base.detect(image, mask))
        return m.idx0, m.kpts0, m.kpts1


# ---- pose tracking against I_0 (acquire by matching, then track) --------------------------


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    """How the servo loops measure the pose of every frame relative to I_0.

    Attributes:
        matcher: re-identification method for acquisition (see Reidentifier); SIFT is
            rotation-invariant, which an in-place turn needs.
        tracker: temporal tracker between acquisitions ("lk", "lk_anchored").
        depth: depth sampling at keypoints. estimator: the pose estimator's settings, by
            default its real-time preset (``REALTIME_ESTIMATOR``: 64 hypotheses, 4 LM steps).
        reacquire_fraction: re-match against I_0 when fewer than this fraction of the
            acquired inliers are still inliers (tracks die during long turns).
        min_inliers: fewer inliers than this count as a lost pose.
        seed: RANSAC key base.
    """

    matcher: str = "sift"
    tracker: str = "lk"
    depth: DepthSamplingConfig = dataclasses.field(default_factory=DepthSamplingConfig)
    estimator: PoseEstimatorConfig = REALTIME_ESTIMATOR
    reacquire_fraction: float = 0.3
    min_inliers: int = 12
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.reacquire_fraction < 1:
            raise ValueError(
                f"reacquire_fraction must lie in [0, 1), got {self.reacquire_fraction}"
            )
        if self.min_inliers < 3:
            raise ValueError(f"min_inliers must be >= 3, got {self.min_inliers}")


class PoseTracker:
    """Relative pose (R, t) of the body in each new frame w.r.t. the identification's I_0.

    ``acquire`` matches the frame to I_0 and keeps the RANSAC inliers as S'; ``update`` tracks
    S' into the next frame and re-acquires when too few inliers remain. Returns None when the
    pose cannot be trusted.
    """

    def __init__(self, ident: Identification, cfg: TrackingConfig | None = None) -> None:
        self.ident = ident
        self.cfg = cfg = cfg or TrackingConfig()
        self.reid = Reidentifier(cfg.matcher, ident.reference.rgb, ident.body_mask)
        self.estimator = PoseEstimator(cfg.estimator, ident.reference.intrinsics, seed=cfg.seed)
        self._depth_kw = cfg.depth.kwargs()
        self._tracker = None
        self._P0: np.ndarray | None = None
        self._n_acquired = 0
        self.acquisitions = 0
        self.tracker_hook: Callable[[Any], Any] | None = None  # wraps every new tracker

    def acquire(self, frame: RGBDFrame) -> PoseEstimate | None:
        _, kpts0, kpts1 = self.reid.match(frame.rgb, None)
        if len(kpts0) < 3:
            return None
        P0, v0 = frame_points(self.ident.reference, kpts0, **self._depth_kw)
        P1, v1 = frame_points(frame, kpts1, **self._depth_kw)
        est = self.estimator(P0, P1, v0 & v1)
        self.acquisitions += 1
        if not est.ok or est.num_inliers < self.cfg.min_inliers:
            return None  # keep the current tracks, if any
        keep = est.inliers
        self._P0 = P0[keep]
        tracker = make_tracker(self.cfg.tracker)
        self._tracker = self.tracker_hook(tracker) if self.tracker_hook else tracker
        self._tracker.reset(frame.rgb, kpts1[keep])
        self._n_acquired = int(keep.sum())
        return est

    def update(self, frame: RGBDFrame) -> PoseEstimate | None:
        """Track S' into ``frame``; re-acquire when lost or thinned out."""
        if self._tracker is None:
            return self.acquire(frame)
        uv, vis = self._tracker.step(frame.rgb)
        P, valid = frame_points(frame, uv, **self._depth_kw)
        est = self.estimator(self._P0, P, valid & vis)
        good = est.ok and est.num_inliers >= self.cfg.min_inliers
        if good and est.num_inliers >= self.cfg.reacquire_fraction * self._n_acquired:
            return est
        again = self.acquire(frame)
        if again is not None:
            return again
        return est if good else None  # thinned out but still trustworthy: keep tracking
