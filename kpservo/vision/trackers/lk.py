"""Pyramidal Lucas–Kanade (Bouguet's OpenCV implementation) with a forward–backward check and
drift-free affine refinement against the first frame.

Forward–backward error (Kalal et al., ICPR 2010): track k→k+1, then the result back k+1→k;
a point whose round trip misses its start by more than ``fb_threshold`` pixels is lost.

Frame-to-frame translation-only LK drifts: each step's small bias (the window's content
rotates and shears as the body turns) accumulates, about a pixel per hundred frames on the
T-shape. As in Shi & Tomasi ("Good features to track", CVPR 1994), each point therefore also
keeps its template from the frame it was seeded in and, after the frame-to-frame step, is
aligned to that template with an affine warp (inverse-compositional Lucas–Kanade, Baker &
Matthews, IJCV 2004, Sec. 3), with gain and bias normalised. The frame-to-frame step gives
the prediction, the template gives the position: errors no longer add up over the sequence.
A point whose aligned template correlates (ZNCC) below ``min_ncc`` is lost.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from kpservo.vision.matchers.protocol import to_gray
from kpservo.vision.trackers.protocol import Tracks, check_points, track_by_steps


class LKTracker:
    """Frame-to-frame pyramidal LK.

    Args:
        win_size: LK window, pixels (square).
        max_level: pyramid levels above the base (0 = single level).
        fb_threshold: forward–backward round-trip error above which a point is lost, pixels.
        max_iters, eps: LK stopping criteria per level.
        min_eig_threshold: OpenCV's minimum eigenvalue test (textureless windows are lost).
        border: points closer than this to the image border are lost, pixels.
        refine: affine alignment to the seed frame's template after each step (see module).
        template_size: odd template side, pixels.
        refine_iters: Gauss–Newton iterations of the alignment.
        min_ncc: after alignment, ZNCC with the template below this -> lost.
        max_refine_shift: an alignment that moves a point more than this from the
            frame-to-frame prediction is rejected (the point is lost), pixels.
    """

    name = "lk"

    def __init__(
        self,
        win_size: int = 21,
        max_level: int = 3,
        fb_threshold: float = 1.0,
        max_iters: int = 30,
        eps: float = 0.01,
        min_eig_threshold: float = 1e-4,
        border: float = 2.0,
        refine: bool = True,
        template_size: int = 21,
        refine_iters: int = 15,
        min_ncc: float = 0.8,
        max_refine_shift: float = 3.0,
    ) -> None:
        if win_size < 3:
            raise ValueError(f"win_size must be >= 3, got {win_size}")
        if not fb_threshold > 0:
            raise ValueError(f"fb_threshold must be positive, got {fb_threshold}")
        self.win_size = int(win_size)
        self.max_level = int(max_level)
        self.fb_threshold = float(fb_threshold)
        self.criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(max_iters), eps)
        self.min_eig_threshold = float(min_eig_threshold)
        self.border = float(border)
        if template_size < 5 or template_size % 2 == 0:
            raise ValueError(f"template_size must be odd and >= 5, got {template_size}")
        self.refine = bool(refine)
        self.template_size = int(template_size)
        self.refine_iters = int(refine_iters)
        self.min_ncc = float(min_ncc)
        self.max_refine_shift = float(max_refine_shift)
        self._tmpl: _Templates | None = None
        self._A: np.ndarray | None = None
        self._prev: np.ndarray | None = None
        self._uv: np.ndarray | None = None
        self._vis: np.ndarray | None = None

    def _lk(self, a: np.ndarray, b: np.ndarray, p: np.ndarray):
        q, st, _ = cv2.calcOpticalFlowPyrLK(
            a,
            b,
            p.reshape(-1, 1, 2),
            None,
            winSize=(self.win_size, self.win_size),
            maxLevel=self.max_level,
            criteria=self.criteria,
            minEigThreshold=self.min_eig_threshold,
        )
        return q.reshape(-1, 2), st.reshape(-1).astype(bool)

    def reset(self, image: np.ndarray, uv: np.ndarray) -> None:
        self._prev = to_gray(image)
        self._uv = check_points(uv).copy()
        self._vis = np.ones(self._uv.shape[0], bool)
        if self.refine:
            self._tmpl = _Templates(self._prev, self._uv, self.template_size)
            self._A = np.tile(np.eye(2), (self._uv.shape[0], 1, 1))

    def step(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._prev is None:
            raise RuntimeError("LKTracker.step called before reset")
        cur = to_gray(image)
        if cur.shape != self._prev.shape:
            raise ValueError(f"frame size changed from {self._prev.shape} to {cur.shape}")
        alive = np.flatnonzero(self._vis)
        if alive.size:
            p0 = self._uv[alive]
            p1, st1 = self._lk(self._prev, cur, p0)
            pb, st2 = self._lk(cur, self._prev, p1)
            fb = np.linalg.norm(pb - p0, axis=1)
            h, w = cur.shape
            b = self.border
            inside = (
                (p1[:, 0] >= b)
                & (p1[:, 0] <= w - 1 - b)
                & (p1[:, 1] >= b)
                & (p1[:, 1] <= h - 1 - b)
            )
            ok = st1 & st2 & np.isfinite(fb) & (fb <= self.fb_threshold) & inside
            if self.refine:
                # The template of the seed frame is the stronger test: every live point is
                # aligned (from the LK prediction where the round trip passed, else from where
                # it was), and the alignment's ZNCC decides what is lost.
                start = np.where(ok[:, None], p1, p0)
                uv_r, A_r, ncc = self._tmpl.align(
                    cur, alive, start, self._A[alive], self.refine_iters
                )
                ok = (
                    np.isfinite(ncc)
                    & (ncc >= self.min_ncc)
                    & (np.linalg.norm(uv_r - start, axis=1) <= self.max_refine_shift)
                    & (uv_r[:, 0] >= b)
                    & (uv_r[:, 0] <= w - 1 - b)
                    & (uv_r[:, 1] >= b)
                    & (uv_r[:, 1] <= h - 1 - b)
                )
                p1 = uv_r
                self._A[alive[ok]] = A_r[ok]
            self._uv[alive[ok]] = p1[ok]
            self._vis[alive[~ok]] = False
        self._prev = cur
        return self._uv.copy(), self._vis.copy()

    def track(self, images: Iterable[np.ndarray], uv0: np.ndarray) -> Tracks:
        return track_by_steps(self, images, uv0)


class _Templates:
    """Per-point templates of the seed frame and the inverse-compositional affine alignment.

    Warp of point i: x_img = A_i x + c_i for template offsets x in [-r, r]² (A_i = I, c_i = seed
    at the seed frame). Parameters of the incremental warp (I + D) x + d are ordered
    p = (D11, D21, D12, D22, d1, d2).
    """

    def __init__(self, image: np.ndarray, uv: np.ndarray, size: int) -> None:
        r = size // 2
        g = np.arange(-r, r + 1, dtype=np.float32)
        self.dx, self.dy = np.meshgrid(g, g)  # (S, S) offsets, x = column
        img = image.astype(np.float32)
        # Template and its gradient from a one-pixel larger patch (central differences).
        g1 = np.arange(-r - 1, r + 2, dtype=np.float32)
        ex, ey = np.meshgrid(g1, g1)
        big = _sample(img, uv[:, None, None, 0] + ex, uv[:, None, None, 1] + ey)  # (N, S+2, S+2)
        T = big[:, 1:-1, 1:-1]
        Tx = 0.5 * (big[:, 1:-1, 2:] - big[:, 1:-1, :-2])
        Ty = 0.5 * (big[:, 2:, 1:-1] - big[:, :-2, 1:-1])
        n = uv.shape[0]
        p = size * size
        self.T = T.reshape(n, p).astype(np.float32)
        dx, dy = self.dx.reshape(-1), self.dy.reshape(-1)
        tx, ty = Tx.reshape(n, p), Ty.reshape(n, p)
        # Steepest-descent images (Baker & Matthews eq. 31 for the affine warp), (N, P, 6).
        # (Gain/bias normalisation takes the error on zero-mean patches; the weighted mean of
        # these is projected out in ``align``.)
        self.sd_raw = np.stack([tx * dx, ty * dx, tx * dy, ty * dy, tx, ty], axis=2).astype(
            np.float32
        )
        # Unit weights: the zero-mean steepest-descent images and their constant Hessian.
        self.sd_zm = self.sd_raw - self.sd_raw.mean(axis=1, keepdims=True)
        H = (self.sd_zm.transpose(0, 2, 1) @ self.sd_zm).astype(np.float64)
        self.H_inv = np.linalg.inv(H + 1e-3 * np.eye(6))

    def align(
        self,
        image: np.ndarray,
        idx: np.ndarray,
        c: np.ndarray,
        A: np.ndarray,
        iters: int,
        min_ncc: float = 0.9,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Align templates ``idx``: plain least squares first (one constant Hessian per
        template, cheap), then the robust version for those whose ZNCC stays below
        ``min_ncc`` (templates that overlap what does not move with the point)."""
        img = image.astype(np.float32)
        c1, A1, z1 = self._align_ls(img, idx, c, A, iters)
        redo = np.flatnonzero(~(z1 >= min_ncc))
        if redo.size:
            c2, A2, z2 = self._align_robust(img, idx[redo], c[redo], A[redo], iters)
            better = z2 > z1[redo]
            c1[redo[better]], A1[redo[better]], z1[redo[better]] = (
                c2[better],
                A2[better],
                z2[better],
            )
        return c1, A1, z1

    def _align_ls(self, img, idx, c, A, iters):
        """Inverse-compositional affine LK, unit weights (constant Hessian per template)."""
        c = c.astype(np.float64).copy()
        A = A.astype(np.float64).copy()
        dx, dy = self.dx.reshape(-1), self.dy.reshape(-1)
        T, sd, H_inv = self.T[idx], self.sd_zm[idx], self.H_inv[idx]
        w = np.ones_like(T)
        active = np.arange(len(idx))
        for _ in range(iters):
            if active.size == 0:
                break
            e, _ = self._residual(img, c[active], A[active], T[active], w[active], dx, dy)
            g = sd[active].transpose(0, 2, 1) @ e[:, :, None]
            dp = (H_inv[active] @ g.astype(np.float64))[:, :, 0]
            active = self._update(c, A, active, dp)
        zncc, _ = self._residual(img, c, A, T, w, dx, dy, zncc=True)
        ok = np.all(np.isfinite(c), axis=1) & np.all(np.isfinite(A), axis=(1, 2))
        return c.astype(np.float32), A, np.where(ok & np.isfinite(zncc), zncc, -1.0)

    @staticmethod
    def _update(c, A, active, dp):
        """Apply W <- W ∘ W(Δp)^-1 to rows ``active`` in place: A <- A (I + D)^-1,
        c <- c − A_new d. -> the rows that still move."""
        D = np.stack([[1 + dp[:, 0], dp[:, 2]], [dp[:, 1], 1 + dp[:, 3]]]).transpose(2, 0, 1)
        Aa = A[active] @ np.linalg.inv(D)
        c[active] = c[active] - np.einsum("nij,nj->ni", Aa, dp[:, 4:6])
        A[active] = Aa
        moving = np.abs(dp[:, 4:6]).max(axis=1) > 1e-3
        return active[moving & np.all(np.isfinite(dp), axis=1)]

    def _align_robust(self, img, idx, c, A, iters):
        """Align templates ``idx`` in ``image`` from (c (M, 2), A (M, 2, 2)) -> (c, A, zncc).

        Iteratively reweighted: template pixels whose residual is an outlier (Tukey's biweight
        on the residual's robust scale) stop pulling, so a template that overlaps the moving
        background at the body's edge still locks onto the body's part of it. Gain and bias
        are normalised with the same weights. ``zncc`` is the weighted ZNCC at the end.
        """
        c = c.astype(np.float64).copy()
        A = A.astype(np.float64).copy()
        dx, dy = self.dx.reshape(-1), self.dy.reshape(-1)
        active = np.arange(len(idx))
        w_all = np.ones((len(idx), dx.size), np.float32)
        for _ in range(iters):
            if active.size == 0:
                break
            ca, Aa, wa = c[active], A[active], w_all[active]  # noqa: F841
            T, sd0 = self.T[idx[active]], self.sd_raw[idx[active]]
            e, wn = self._residual(img, ca, Aa, T, wa, dx, dy)
            # Tukey biweight, c = 4.685 σ, σ from the MAD (floored: noise-free renders).
            sigma = 1.4826 * np.median(np.abs(e), axis=1, keepdims=True)
            sigma = np.maximum(sigma, 0.5)
            r = e / (4.685 * sigma)
            wa = np.where(np.abs(r) < 1.0, (1.0 - r * r) ** 2, 0.0).astype(np.float32)
            w_all[active] = wa
            sd = sd0 - np.einsum("np,npi->ni", wn, sd0)[:, None, :]
            wsd = (wa[:, :, None] * sd).transpose(0, 2, 1)  # (M, 6, P)
            H = (wsd @ sd).astype(np.float64) + 1e-3 * np.eye(6)
            g = (wsd @ e[:, :, None]).astype(np.float64)
            dp = np.linalg.solve(H, g)[:, :, 0]
            active = self._update(c, A, active, dp)
        e, wn = self._residual(img, c, A, self.T[idx], w_all, dx, dy, zncc=True)
        zncc = e
        ok = np.all(np.isfinite(c), axis=1) & np.all(np.isfinite(A), axis=(1, 2))
        zncc = np.where(ok & np.isfinite(zncc), zncc, -1.0)
        return c.astype(np.float32), A, zncc

    def _residual(self, img, c, A, T, w, dx, dy, zncc=False):
        """Gain/bias-normalised residual (M, P) and normalised weights, or (zncc=True) the
        weighted ZNCC (M,) instead of the residual."""
        I = self._warp(img, c, A, dx, dy)
        wn = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-9)
        T_zm = T - (wn * T).sum(axis=1, keepdims=True)
        I_zm = I - (wn * I).sum(axis=1, keepdims=True)
        T_sd = np.sqrt((wn * T_zm**2).sum(axis=1, keepdims=True)) + 1e-6
        I_sd = np.sqrt((wn * I_zm**2).sum(axis=1, keepdims=True)) + 1e-6
        if zncc:
            return (wn * I_zm * T_zm).sum(axis=1) / (I_sd[:, 0] * T_sd[:, 0]), wn
        return I_zm * (T_sd / I_sd) - T_zm, wn

    @staticmethod
    def _warp(img, c, A, dx, dy):
        u = c[:, 0:1] + A[:, 0, 0:1] * dx + A[:, 0, 1:2] * dy
        v = c[:, 1:2] + A[:, 1, 0:1] * dx + A[:, 1, 1:2] * dy
        return _sample(img, u, v)


def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 image at (u, v) arrays of any (same) shape; borders
    replicated. -> float64 array of that shape."""
    shape = u.shape
    if u.size == 0:
        return np.zeros(shape, np.float32)
    # remap needs both map sides below 32767: one row per point.
    cols = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    mu = np.ascontiguousarray(u, np.float32).reshape(-1, cols)
    mv = np.ascontiguousarray(v, np.float32).reshape(-1, cols)
    out = cv2.remap(img, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(shape)


def seed_points(
    image: np.ndarray,
    max_points: int = 300,
    *,
    mask: np.ndarray | None = None,
    quality: float = 0.01,
    min_distance: float = 7.0,
    block_size: int = 7,
) -> np.ndarray:
    """Shi–Tomasi corners to track -> (N, 2) float32 pixels (N ≤ max_points, 0 if textureless)."""
    gray = to_gray(image)
    cv_mask = None
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != gray.shape:
            raise ValueError(f"mask must be {gray.shape}, got {mask.shape}")
        cv_mask = mask.astype(np.uint8) * 255
    pts = cv2.goodFeaturesToTrack(
        gray, max_points, quality, min_distance, mask=cv_mask, blockSize=block_size
    )
    if pts is None:
        return np.zeros((0, 2), np.float32)
    return pts.reshape(-1, 2).astype(np.float32)
