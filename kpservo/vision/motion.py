"""Static-camera motion: a mask of the moving body, and moving-keypoint discovery.

Eye-to-hand servoing has a still camera, so whatever changes over a sequence is the body
(paper Sec. III-A: "a motion mask on the moving object", a standard operation). The background
is the per-pixel temporal median of the sequence (the body covers any pixel for less than half
of the frames unless it barely moves); a frame's mask is where it differs from that background,
cleaned by morphological opening and closing. Moving keypoints (paper Sec. III-B) are seeded
over the whole image, tracked, and kept when they move at least ``min_displacement_px``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

from kpservo.vision.trackers.lk import LKTracker, seed_points
from kpservo.vision.trackers.protocol import Tracker


def _stack(images: Sequence[np.ndarray]) -> np.ndarray:
    arr = np.asarray(images)
    if arr.ndim not in (3, 4) or arr.dtype != np.uint8 or arr.shape[0] < 1:
        raise ValueError(f"images must be (T, H, W[, 3]) uint8, got {arr.shape} {arr.dtype}")
    return arr


def background_median(images: Sequence[np.ndarray]) -> np.ndarray:
    """(T, H, W[, 3]) uint8 -> (H, W[, 3]) uint8 per-pixel temporal median."""
    arr = _stack(images)
    return np.median(arr, axis=0).astype(np.uint8)


def _disk(px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))


def clean_mask(mask: np.ndarray, open_px: int = 2, close_px: int = 5) -> np.ndarray:
    """Opening (drops specks ≤ open_px) then closing (fills gaps ≤ close_px); (H, W) bool."""
    m = mask.astype(np.uint8)
    if open_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(open_px))
    if close_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disk(close_px))
    return m.astype(bool)


def motion_masks(
    images: Sequence[np.ndarray],
    *,
    threshold: float = 25.0,
    open_px: int = 2,
    close_px: int = 5,
    background: np.ndarray | None = None,
) -> np.ndarray:
    """Per-frame masks of what differs from the static background.

    Args:
        images: (T, H, W, 3) or (T, H, W) uint8.
        threshold: a pixel moves when its largest per-channel |I − background| exceeds this
            (grey levels, 0–255).
        open_px, close_px: radii of the morphological clean-up, pixels.
        background: (H, W[, 3]) uint8; None = temporal median of ``images``.

    Returns:
        (T, H, W) bool.
    """
    arr = _stack(images)
    bg = background_median(arr) if background is None else np.asarray(background)
    if bg.shape != arr.shape[1:]:
        raise ValueError(f"background must be {arr.shape[1:]}, got {bg.shape}")
    diff = np.abs(arr.astype(np.int16) - bg.astype(np.int16))
    if diff.ndim == 4:
        diff = diff.max(axis=3)
    raw = diff > threshold
    return np.stack([clean_mask(m, open_px, close_px) for m in raw])


def motion_union(images: Sequence[np.ndarray], **kwargs) -> np.ndarray:
    """(H, W) bool: everywhere the body has been over the sequence (union of motion_masks)."""
    return motion_masks(images, **kwargs).any(axis=0)


@dataclasses.dataclass(frozen=True)
class MovingKeypoints:
    """Keypoints found to move with the body.

    Attributes:
        uv0: (N, 2) float32 seeds in frame 0 that passed.
        tracks: (T, N, 2) float32 their tracks; visible: (T, N) bool.
        displacement_px: (N,) their largest distance from uv0 over the sequence, pixels.
        seeds: (S, 2) every seed tried; kept: (S,) bool which passed.
    """

    uv0: np.ndarray
    tracks: np.ndarray
    visible: np.ndarray
    displacement_px: np.ndarray
    seeds: np.ndarray
    kept: np.ndarray


def discover_moving_keypoints(
    images: Sequence[np.ndarray],
    *,
    tracker: Tracker | None = None,
    max_seeds: int = 1000,
    min_displacement_px: float = 10.0,
    min_visible_fraction: float = 1.0,
    seed_quality: float = 0.01,
    seed_min_distance: float = 5.0,
    use_motion_mask: bool = True,
    mask_threshold: float = 25.0,
) -> MovingKeypoints:
    """Seed over the whole image, track, keep the points that move (paper Sec. III-B).

    Args:
        images: (T, H, W, 3) uint8, static camera; frame 0 is the reference.
        tracker: any Tracker (default LK with forward–backward check).
        max_seeds: Shi–Tomasi corners seeded over the whole frame 0 (no region of interest).
        min_displacement_px: keep a point whose largest distance from its seed over the
            sequence is at least this (paper: 10 px).
        min_visible_fraction: keep only points visible in at least this fraction of frames
            (1.0 = tracked to the end).
        use_motion_mask: also require the seed to lie in frame 0's motion mask. A background
            point the body later passes over can be dragged along by the tracker and would
            pass the displacement test; frame 0's mask is the body itself, since the
            background there equals the temporal median.
        mask_threshold: grey-level threshold of that mask (see motion_masks).

    Returns:
        MovingKeypoints.
    """
    arr = _stack(images)
    t = arr.shape[0]
    tracker = tracker or LKTracker()
    seeds = seed_points(arr[0], max_seeds, quality=seed_quality, min_distance=seed_min_distance)
    s = seeds.shape[0]
    if s == 0 or t < 2:
        z2 = np.zeros((0, 2), np.float32)
        return MovingKeypoints(
            z2,
            np.zeros((t, 0, 2), np.float32),
            np.zeros((t, 0), bool),
            np.zeros(0, np.float32),
            seeds,
            np.zeros(s, bool),
        )
    tr = tracker.track(list(arr), seeds)
    disp = np.linalg.norm(tr.uv - tr.uv[0:1], axis=2)
    disp = np.where(tr.visible, disp, 0.0).max(axis=0)
    vis_frac = tr.visible.mean(axis=0)
    kept = (disp >= min_displacement_px) & (vis_frac >= min_visible_fraction - 1e-9)
    if use_motion_mask:
        m0 = motion_masks(arr[:1], threshold=mask_threshold, background=background_median(arr))[0]
        h, w = m0.shape
        j = np.clip(np.rint(seeds[:, 0]).astype(int), 0, w - 1)
        i = np.clip(np.rint(seeds[:, 1]).astype(int), 0, h - 1)
        kept &= m0[i, j]
    return MovingKeypoints(
        seeds[kept], tr.uv[:, kept], tr.visible[:, kept], disp[kept].astype(np.float32), seeds, kept
    )
