"""Temporal keypoint trackers: pyramidal Lucas–Kanade (plain and re-anchored), CoTracker3."""

from kpservo.vision.trackers.anchored import AnchoredLKTracker
from kpservo.vision.trackers.lk import LKTracker, seed_points
from kpservo.vision.trackers.protocol import Tracker, Tracks, track_by_steps

__all__ = [
    "AnchoredLKTracker",
    "LKTracker",
    "Tracker",
    "Tracks",
    "seed_points",
    "track_by_steps",
    "make_tracker",
]


def make_tracker(name: str, **kwargs) -> Tracker:
    """A tracker by name: ``lk`` (frame to frame), ``lk_anchored`` (re-anchored to the first
    frame: no drift) or ``cotracker3``."""
    if name == "lk":
        return LKTracker(**kwargs)
    if name == "lk_anchored":
        return AnchoredLKTracker(**kwargs)
    if name in ("cotracker3", "cotracker"):
        from kpservo.vision.trackers.cotracker import CoTracker3Tracker

        return CoTracker3Tracker(**kwargs)
    raise ValueError(f"unknown tracker {name!r}; use 'lk', 'lk_anchored' or 'cotracker3'")
