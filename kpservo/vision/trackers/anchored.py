"""Drift-free LK: frame-to-frame LK, then every point re-anchored to its appearance in the
first frame.

Frame-to-frame LK accumulates a small bias each step when the body rotates (the square window's
content rotates with it: ~0.25 px per 3° step here), so after 100 frames tracks are pixels off
and poses are biased. Here each step (1) tracks prev → cur with LK and a forward–backward check,
(2) fits the homography H from the reference seeds to those predictions (RANSAC; exact for a
planar face, a good first order for any body), (3) warps the reference image by H so that the
body looks as it does now, and (4) runs LK from the warped reference to the current frame
starting at the prediction. Step (4) measures each point against the reference texture itself,
so errors no longer add up (the classic template-update remedy of Matthews et al., PAMI 2004,
"The template update problem", strategy 3).
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from kpservo.vision.matchers.protocol import to_gray
from kpservo.vision.trackers.protocol import Tracks, check_points, track_by_steps


def _roi(uv: np.ndarray, shape: tuple[int, int], margin: int) -> tuple[int, int, int, int]:
    """Bounding box (x0, y0, x1, y1) of ``uv`` grown by ``margin``, clipped to the image."""
    h, w = shape
    x0 = max(int(np.floor(uv[:, 0].min())) - margin, 0)
    y0 = max(int(np.floor(uv[:, 1].min())) - margin, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + margin + 1, w)
    y1 = min(int(np.ceil(uv[:, 1].max())) + margin + 1, h)
    return x0, y0, x1, y1


class AnchoredLKTracker:
    """LK tracking re-anchored to the reference frame every step (no drift).

    Args:
        win_size, max_level, fb_threshold: of the frame-to-frame pass (see LKTracker).
        anchor_win_size: LK window of the anchoring pass, pixels.
        anchor_max_move_px: an anchored position farther than this from the frame-to-frame
            prediction is rejected (the point is lost), pixels.
        ransac_px: homography RANSAC reprojection threshold, pixels.
        roi_margin_px: both LK passes run on crops around the points grown by this margin
            (the frame-to-frame motion must stay below it); the warp is computed only there.
            Cuts the per-step cost ~4× at 640×400 for a body a fifth of the image wide.
        predict_points: the frame-to-frame pass (forward and backward, ~80 % of a step's
            time) tracks at most this many of the live points, evenly spread over their order;
            the homography it gives predicts the others for the anchoring pass, which measures
            every point as before. None = all points (the default).
    """

    name = "lk_anchored"

    def __init__(
        self,
        win_size: int = 21,
        max_level: int = 3,
        fb_threshold: float = 1.0,
        anchor_win_size: int = 15,
        anchor_max_move_px: float = 3.0,
        ransac_px: float = 2.0,
        roi_margin_px: int = 48,
        predict_points: int | None = None,
    ) -> None:
        if predict_points is not None and predict_points < 8:
            raise ValueError(f"predict_points must be >= 8 or None, got {predict_points}")
        self.predict_points = predict_points
        self.roi_margin = int(roi_margin_px)
        self.win = int(win_size)
        self.max_level = int(max_level)
        self.fb_threshold = float(fb_threshold)
        self.anchor_win = int(anchor_win_size)
        self.anchor_max_move = float(anchor_max_move_px)
        self.ransac_px = float(ransac_px)
        self.criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        self._ref: np.ndarray | None = None
        self._uv_ref: np.ndarray | None = None
        self._prev: np.ndarray | None = None
        self._uv: np.ndarray | None = None
        self._vis: np.ndarray | None = None

    def _lk(self, a, b, p):
        q, st, _ = cv2.calcOpticalFlowPyrLK(
            a, b, p.reshape(-1, 1, 2), None, winSize=(self.win, self.win),
            maxLevel=self.max_level, criteria=self.criteria,
        )  # fmt: skip
        return q.reshape(-1, 2), st.reshape(-1).astype(bool)

    def _frame_to_frame(self, cur: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """prev → cur with a forward–backward check (Kalal et al., ICPR 2010)."""
        uv, vis = self._uv.copy(), self._vis.copy()
        alive = np.flatnonzero(vis)
        m = self.predict_points
        if m is not None and alive.size > m:
            alive = alive[np.linspace(0, alive.size - 1, m).round().astype(int)]
            vis[:] = False
            vis[alive] = True
        if alive.size:
            x0, y0, x1, y1 = _roi(uv[alive], cur.shape, self.roi_margin)
            off = np.array([x0, y0], np.float32)
            a, b = self._prev[y0:y1, x0:x1], cur[y0:y1, x0:x1]
            p0 = uv[alive]
            p1, st1 = self._lk(a, b, p0 - off)
            pb, st2 = self._lk(b, a, p1)
            p1, pb = p1 + off, pb + off
            fb = np.linalg.norm(pb - p0, axis=1)
            h, w = cur.shape
            inside = (p1[:, 0] >= 2) & (p1[:, 0] <= w - 3) & (p1[:, 1] >= 2) & (p1[:, 1] <= h - 3)
            ok = st1 & st2 & np.isfinite(fb) & (fb <= self.fb_threshold) & inside
            uv[alive[ok]] = p1[ok]
            vis[alive[~ok]] = False
        return uv, vis

    def reset(self, image: np.ndarray, uv: np.ndarray) -> None:
        self._ref = to_gray(image)
        self._uv_ref = check_points(uv).copy()
        self._prev = self._ref
        self._uv = self._uv_ref.copy()
        self._vis = np.ones(self._uv.shape[0], bool)

    def reset_anchored(
        self,
        ref_image: np.ndarray,
        ref_uv: np.ndarray,
        image: np.ndarray,
        uv: np.ndarray,
        visible: np.ndarray,
    ) -> None:
        """Anchor to ``ref_image``/``ref_uv`` (e.g. the reference I_0 and its keypoints) while
        tracking on from ``image``, where the same points are at ``uv`` (``visible`` (N,) bool):
        tracks then never drift from the reference's texture however long the run."""
        self._ref = to_gray(ref_image)
        self._uv_ref = check_points(ref_uv).copy()
        self._prev = to_gray(image)
        self._uv = check_points(uv).copy()
        self._vis = np.asarray(visible, bool).copy()
        if self._vis.shape != (self._uv.shape[0],) or self._uv.shape != self._uv_ref.shape:
            raise ValueError("ref_uv, uv and visible must describe the same N points")

    def refine_against_reference(
        self, H: np.ndarray, image: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where the reference points are in ``image``, given a homography ``H`` (ref → image)
        that predicts them to within a few pixels (e.g. from matched features): the anchoring
        pass alone. -> (uv (N, 2), found (N,) bool)."""
        if self._ref is None:
            raise RuntimeError("reset before refine_against_reference")
        cur = to_gray(image)
        start = cv2.perspectiveTransform(self._uv_ref.reshape(-1, 1, 2).astype(np.float64), H)
        start = start.reshape(-1, 2).astype(np.float32)
        return self._anchor(cur, H, start, np.zeros(len(start), bool), start)

    def step(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._ref is None:
            raise RuntimeError("AnchoredLKTracker.step called before reset")
        cur = to_gray(image)
        if cur.shape != self._ref.shape:
            raise ValueError(f"frame size changed from {self._ref.shape} to {cur.shape}")
        uv_pred, vis = self._frame_to_frame(cur)
        self._prev = cur
        self._uv, self._vis = uv_pred, vis
        idx = np.flatnonzero(vis)
        if idx.size < 4:
            return uv_pred.copy(), vis.copy()
        H, inl = cv2.findHomography(
            self._uv_ref[idx].astype(np.float64), uv_pred[idx].astype(np.float64),
            cv2.RANSAC, self.ransac_px,
        )  # fmt: skip
        if H is None or not np.all(np.isfinite(H)):
            return uv_pred.copy(), vis.copy()
        # Every point is re-measured against the reference, the lost ones too: a point whose
        # frame-to-frame track broke (occlusion, a fast turn) comes back once the homography
        # predicts it well again.
        start = cv2.perspectiveTransform(self._uv_ref.reshape(-1, 1, 2).astype(np.float64), H)
        start = start.reshape(-1, 2).astype(np.float32)
        uv, vis = self._anchor(cur, H, start, vis, uv_pred)
        self._uv, self._vis = uv, vis  # the next frame-to-frame pass starts anchored
        return uv.copy(), vis.copy()

    def _anchor(self, cur, H, start, vis, uv_pred):
        """LK from the reference warped by H to ``cur``; guesses: uv_pred where vis, else the
        warped position ``start``. -> (uv, found)."""
        h, w = cur.shape
        guess = np.where(vis[:, None], uv_pred, start).astype(np.float32)
        inside = (
            (guess[:, 0] >= 2)
            & (guess[:, 0] <= w - 3)
            & (guess[:, 1] >= 2)
            & (guess[:, 1] <= h - 3)
        )
        if not np.any(inside):
            return uv_pred.copy(), np.zeros_like(vis)
        x0, y0, x1, y1 = _roi(guess[inside], cur.shape, self.anchor_win)
        off = np.array([x0, y0], np.float32)
        shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        warped = cv2.warpPerspective(
            self._ref, shift @ H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR
        )
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            warped, np.ascontiguousarray(cur[y0:y1, x0:x1]), (start - off).reshape(-1, 1, 2),
            (guess - off).reshape(-1, 1, 2).copy(),
            winSize=(self.anchor_win, self.anchor_win), maxLevel=1, criteria=self.criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )  # fmt: skip
        p1 = p1.reshape(-1, 2) + off
        st = st.reshape(-1).astype(bool)
        move = np.linalg.norm(p1 - guess, axis=1)
        good = st & inside & np.isfinite(move) & (move <= self.anchor_max_move)
        uv = np.where(good[:, None], p1, uv_pred).astype(np.float32)
        return uv, good

    def track(self, images: Iterable[np.ndarray], uv0: np.ndarray) -> Tracks:
        return track_by_steps(self, images, uv0)
