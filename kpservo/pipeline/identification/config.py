"""Settings of the identification stage: depth sampling at keypoints, and the stage's own."""

from __future__ import annotations

import dataclasses

from kpservo.identify.configspace import (
    DEFAULT_MIN_EXPLAINED,
    DEFAULT_NOISE_FLOOR_T_M,
    TRACKED_NOISE_FLOOR_R_RAD,
)
from kpservo.pipeline.estimate import PoseEstimatorConfig
from kpservo.vision.camera import DEPTH_METHODS


@dataclasses.dataclass(frozen=True)
class DepthSamplingConfig:
    """How depth is read at a keypoint (see kpservo.vision.camera.sample_depth).

    Attributes:
        method: "nearest", "bilinear" or "median".
        window: median window, pixels (odd). A 5×5 median cuts i.i.d. depth noise ~4×.
        edge_threshold: reject samples whose window spans more than this fraction of z.
    """

    method: str = "median"
    window: int = 5
    edge_threshold: float | None = None

    def __post_init__(self) -> None:
        # sample_depth checks the same, but only once frames are in: refuse at start-up.
        if self.method not in DEPTH_METHODS:
            raise ValueError(f"depth method must be one of {DEPTH_METHODS}, got {self.method!r}")
        if self.method == "median" and (self.window < 1 or self.window % 2 == 0):
            raise ValueError(f"depth window must be a positive odd number, got {self.window}")
        if self.edge_threshold is not None and not self.edge_threshold > 0:
            raise ValueError(f"edge_threshold must be positive or None, got {self.edge_threshold}")

    def kwargs(self) -> dict:
        return {"method": self.method, "window": self.window, "edge_threshold": self.edge_threshold}


@dataclasses.dataclass(frozen=True)
class IdentificationConfig:
    """Settings of the identification stage (plain values; every field documented).

    Attributes:
        tracker: temporal tracker name ("lk", "cotracker3").
        max_seeds: keypoints seeded over the whole first image.
        body_seed_spacing_px: after the moving region is found, a grid of seeds with this
            spacing is laid inside the body's silhouette in I_0 (far denser than corner
            detection gives: the anchored LK tracks any textured patch); they must pass the same
            displacement test. 0 disables the second pass.
        min_visible_fraction: keep keypoints tracked in at least this fraction of the frames.
        min_displacement_px: a seed is on the body if it moves at least this far (paper: 10 px).
        edge_margin_px: drop keypoints closer than this to the body's silhouette in I_0. Corners
            on the outline are not body-fixed (their LK windows straddle the background and
            slide along the edge) and their depth mixes body and background.
        depth: depth sampling at keypoints.
        estimator: RANSAC-KU settings.
        ratio_threshold: σ_d/σ_{d+1} rank threshold (paper: 10).
        noise_floor_t_m, noise_floor_r_rad: RMS amplitude below which a principal direction
            counts as noise (see discover_config_space); the defaults and their reasons are
            ``identify.configspace`` (``TRACKED_NOISE_FLOOR_R_RAD``: the batch engine's too).
        translation_origin: "pivot" (pivot-compensated translations) or "raw" (paper's KU t).
        min_explained: with the pivot, a principal direction counts as motion only if the
            excitation commands explain this share (R²) of its per-step increments (see
            discover_config_space, ``DEFAULT_MIN_EXPLAINED``); 0 = the paper's rule alone.
        robust_fit: fit M with a Huber loss (IRLS) instead of plain least squares.
        still_frames: K, frames of the still body recorded before the excitation; I_0's depth
            is their per-pixel mean (``average_still_frames``), the reference 3D points of every
            pose. A stereo camera's per-frame depth jitter averages out over them (its static
            error does not); 30 is about 3 s at 10 Hz. 1 = a single frame.
        reference_passes: times the reference points' depth is re-measured through the
            sequence's poses (``refine_reference_points``: the static error, fixed in image
            coordinates, averages out as the body moves) and the poses estimated again. 0 = off.
        seed: base of the RANSAC keys.
    """

    tracker: str = "lk_anchored"
    max_seeds: int = 1000
    body_seed_spacing_px: int = 3
    min_visible_fraction: float = 0.5
    min_displacement_px: float = 10.0
    edge_margin_px: int = 6
    depth: DepthSamplingConfig = dataclasses.field(default_factory=DepthSamplingConfig)
    estimator: PoseEstimatorConfig = dataclasses.field(default_factory=PoseEstimatorConfig)
    ratio_threshold: float = 10.0
    noise_floor_t_m: float = DEFAULT_NOISE_FLOOR_T_M
    noise_floor_r_rad: float = TRACKED_NOISE_FLOOR_R_RAD
    translation_origin: str = "pivot"
    min_explained: float = DEFAULT_MIN_EXPLAINED
    robust_fit: bool = False
    still_frames: int = 30
    reference_passes: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.still_frames < 1:
            raise ValueError(f"still_frames must be >= 1, got {self.still_frames}")
        if not 0.0 <= self.min_explained < 1.0:
            raise ValueError(f"min_explained must lie in [0, 1), got {self.min_explained}")
        if self.reference_passes < 0:
            raise ValueError(f"reference_passes must be >= 0, got {self.reference_passes}")
        if self.max_seeds < 3:
            raise ValueError(
                f"max_seeds must be >= 3 (a pose needs 3 keypoints), got {self.max_seeds}"
            )
        if not self.min_displacement_px > 0:
            raise ValueError(
                f"min_displacement_px must be positive, got {self.min_displacement_px}"
            )
        if not 0.0 <= self.min_visible_fraction <= 1.0:
            raise ValueError(
                f"min_visible_fraction must lie in [0, 1], got {self.min_visible_fraction}"
            )
        if self.edge_margin_px < 0 or self.body_seed_spacing_px < 0:
            raise ValueError("edge_margin_px and body_seed_spacing_px must be >= 0")
        if not self.ratio_threshold >= 1.0:
            raise ValueError(f"ratio_threshold must be >= 1, got {self.ratio_threshold}")
        if self.translation_origin not in ("pivot", "raw"):
            raise ValueError(
                f"translation_origin must be 'pivot' or 'raw', got {self.translation_origin!r}"
            )
