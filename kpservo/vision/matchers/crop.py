"""Crop matcher: any matcher, detecting only around a mask."""

from __future__ import annotations

import numpy as np

from kpservo.vision.matchers.protocol import Features, MatcherBase


class CropMatcher(MatcherBase):
    """Any matcher, detecting only in the bounding box of the mask (plus a margin).

    XFeat's cost scales with the image it sees: a 640×400 frame in which the RVR covers ~4 %
    costs ~5× a crop around it, with the same keypoints inside the mask.
    """

    def __init__(self, base: MatcherBase, margin_px: int = 16) -> None:
        self.base = base
        self.margin = int(margin_px)
        self.name = base.name

    def detect(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        if mask is None or not np.any(mask):
            return self.base.detect(image, mask)
        h, w = image.shape[:2]
        ys, xs = np.nonzero(mask)
        m = self.margin
        y0, y1 = max(int(ys.min()) - m, 0), min(int(ys.max()) + m + 1, h)
        x0, x1 = max(int(xs.min()) - m, 0), min(int(xs.max()) + m + 1, w)
        # XFeat needs ≥ 32 px a side; grow small boxes.
        y0, y1 = _grow(y0, y1, 64, h)
        x0, x1 = _grow(x0, x1, 64, w)
        f = self.base.detect(np.ascontiguousarray(image[y0:y1, x0:x1]),
                             np.ascontiguousarray(mask[y0:y1, x0:x1]))  # fmt: skip
        kpts = (f.kpts + np.array([x0, y0], np.float32)).astype(np.float32)
        return Features(kpts, f.desc, f.scores, (w, h))

    def match_features(self, f0: Features, f1: Features):
        return self.base.match_features(f0, f1)

    def prepare_stack(self, refs):
        """The base matcher's batched-scoring stack (see ``XFeatMatcher.prepare_stack``), or
        None when the base has none."""
        prepare = getattr(self.base, "prepare_stack", None)
        return prepare(refs) if prepare is not None else None

    def match_stack(self, stack, f1: Features):
        return self.base.match_stack(stack, f1)

    def match_counts(self, stack, f1: Features) -> np.ndarray:
        return self.base.match_counts(stack, f1)


def _grow(a: int, b: int, size: int, limit: int) -> tuple[int, int]:
    if b - a >= size:
        return a, b
    c = (a + b) // 2
    a = max(0, min(c - size // 2, limit - size))
    return a, min(limit, a + size)
