"""Probes of ``pipeline.profiles``: one tracker or matcher under test, run on rendered frames.

Each has ``name``, ``stride`` (control steps between the frames it is scored on), ``start(rgb,
face_mask) -> uv0`` on I_0 and ``observe(rgb) -> (uv, reported)`` on a later frame.
"""

from __future__ import annotations

import numpy as np


class TrackerProbe:
    """A temporal tracker (``reset``/``step``) seeded on a grid inside the top face."""

    def __init__(self, name: str, tracker, spacing_px: int = 4):
        self.name = name
        self.tracker = tracker
        self.spacing_px = int(spacing_px)
        self.stride = 1  # a tracker must see every frame

    def start(self, rgb: np.ndarray, face_mask: np.ndarray) -> np.ndarray:
        from kpservo.pipeline.identification import grid_seeds
        from kpservo.vision.matchers.protocol import to_gray

        # The identification stage's Shi–Tomasi grid, on the same grey image.
        uv0 = grid_seeds(to_gray(rgb), face_mask, self.spacing_px)
        self.tracker.reset(rgb, uv0)
        return uv0

    def observe(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv, vis = self.tracker.step(rgb)
        return np.asarray(uv, float), np.asarray(vis, bool)


class MatcherProbe:
    """A per-frame matcher (``detect``/``match_features``): I_0 features inside the top face,
    each frame detected over the whole image and matched to them (as the servo stage does)."""

    def __init__(self, name: str, matcher, stride: int = 1):
        self.name = name
        self.matcher = matcher
        self.stride = int(stride)
        self._f0 = None

    def start(self, rgb: np.ndarray, face_mask: np.ndarray) -> np.ndarray:
        self._f0 = self.matcher.detect(rgb, face_mask)
        return np.asarray(self._f0.kpts, float)

    def observe(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(self._f0)
        uv = np.zeros((n, 2))
        rep = np.zeros(n, bool)
        m = self.matcher.match_features(self._f0, self.matcher.detect(rgb, None))
        uv[m.idx0] = m.kpts1
        rep[m.idx0] = True
        return uv, rep


class RotRefProbe:
    """``kpservo.vision.rotref.RotRefMatcher``: the best rotated reference's raw matches (all
    of them, as RANSAC-KU downstream would see them), in I_0 keypoint identities."""

    def __init__(self, name: str, rotref, stride: int = 1):
        self.name = name
        self.rotref = rotref
        self.stride = int(stride)
        self._n = 0

    def start(self, rgb: np.ndarray, face_mask: np.ndarray) -> np.ndarray:
        f0 = self.rotref.set_reference(rgb, face_mask)
        self._n = len(f0)
        return np.asarray(f0.kpts, float)

    def observe(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        res = self.rotref.match(rgb)
        uv = np.zeros((self._n, 2))
        rep = np.zeros(self._n, bool)
        uv[res.matches.idx0] = res.matches.kpts1
        rep[res.matches.idx0] = True
        return uv, rep
