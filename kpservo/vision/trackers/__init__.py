"""Temporal keypoint trackers: pyramidal Lucas–Kanade, CoTracker3 (local weights only)."""

from kpservo.vision.trackers.lk import LKTracker, seed_points
from kpservo.vision.trackers.protocol import Tracker, Tracks, track_by_steps

__all__ = ["LKTracker", "Tracker", "Tracks", "seed_points", "track_by_steps", "make_tracker"]


def make_tracker(name: str, **kwargs) -> Tracker:
    """A tracker by name: ``lk`` or ``cotracker3``."""
    if name == "lk":
        return LKTracker(**kwargs)
    if name in ("cotracker3", "cotracker"):
        from kpservo.vision.trackers.cotracker import CoTracker3Tracker

        return CoTracker3Tracker(**kwargs)
    raise ValueError(f"unknown tracker {name!r}; use 'lk' or 'cotracker3'")
