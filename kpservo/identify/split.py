"""Splitting a rigid group in two where its keypoints hold two motions (NumPy float64).

The pairwise test of ``rigidity`` judges one pair of keypoints at a time, against the noise
of two depths; two links whose relative motion is a few depth-noise standard deviations
(a slide mostly along the rays, a small swing) pass it pair by pair and end up in one group.
Together their keypoints still say it clearly: under the group's one fitted motion, the
residuals of the keypoints of each body follow one pattern over the frames. So the members'
whitened residual series (r_ikᵀ Λ_ik^{1/2}, the depth noise along the ray; ``refine``) are
split by 2-means on their leading principal components, then refined as a two-motion k-means
(each member to the motion that explains it best, the two motions refitted). Whether the
split is real is for the caller to decide (``articulated`` keeps it when the two halves'
relative motion has a dimension).
"""

from __future__ import annotations

import numpy as np

from kpservo.identify import segment


def _whiten(r: np.ndarray, p: np.ndarray, sigma_rel: float, sigma_lat: float) -> np.ndarray:
    """Λ^{1/2} r for Σ = σ² p pᵀ + σ_l² I: the component along the ray scaled by 1/σ_∥,
    the rest by 1/σ_l."""
    n = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-9)
    along = np.sum(r * n, axis=-1, keepdims=True)
    sig_par = np.sqrt(sigma_lat**2 + sigma_rel**2 * np.sum(p * p, axis=-1, keepdims=True))
    return (r - along * n) / sigma_lat + along * n / sig_par


def _two_means(F: np.ndarray, iterations: int = 20) -> np.ndarray:
    """F (n, d) -> (n,) bool, 2-means started from the sign of the first coordinate."""
    lab = F[:, 0] > np.median(F[:, 0])
    for _ in range(iterations):
        if lab.all() or not lab.any():
            break
        c1, c0 = F[lab].mean(0), F[~lab].mean(0)
        new = np.sum((F - c1) ** 2, 1) < np.sum((F - c0) ** 2, 1)
        if np.array_equal(new, lab):
            break
        lab = new
    return lab


def _cost(P, vis, R, t, ok, members, cfg):
    """Mean truncated Mahalanobis cost of every keypoint under one motion (N,)."""
    Y = (np.nan_to_num(P) - t[:, None]) @ R
    use = vis & ok[:, None]
    with np.errstate(all="ignore"):
        X = np.nanmedian(np.where(use[..., None], Y, np.nan), axis=0)
    r = np.nan_to_num(P) - (np.nan_to_num(X)[None] @ R.transpose(0, 2, 1) + t[:, None])
    w = _whiten(r, np.nan_to_num(P), cfg.depth_sigma_rel, cfg.lateral_sigma_m)
    m2 = np.minimum(np.sum(w * w, -1), cfg.fit_gate**2)
    return np.sum(np.where(use, m2, 0.0), 0) / np.maximum(use.sum(0), 1)


def propose_split(P, visible, seg: segment.Segmentation, g: int, cfg: segment.SegmentConfig):
    """Group g of ``seg`` split in two (module docstring) -> (a, b, fit_a, fit_b): member masks
    (N,) bool and their motions (``segment.fit_members``), or None when it cannot be split
    (too few members, or a half too small to be a group)."""
    m = seg.labels == g
    P = np.asarray(P, float)
    vis = np.asarray(visible) & np.all(np.isfinite(P), -1)
    T = vis.shape[0]
    need = cfg.min_group_size
    core = m & (vis.sum(0) >= 0.5 * T) & np.isfinite(seg.points0[:, 0])
    if core.sum() < 4 * need:
        return None
    R, t, ok = seg.R[g], seg.t[g], seg.pose_ok[g]
    Pc = np.nan_to_num(P[:, core])
    r = Pc - (np.einsum("kab,nb->kna", R, seg.points0[core]) + t[:, None])
    w = _whiten(r, Pc, cfg.depth_sigma_rel, cfg.lateral_sigma_m)
    w = np.where((vis[:, core] & ok[:, None])[..., None], np.clip(w, -5, 5), 0.0)
    F = w.transpose(1, 0, 2).reshape(core.sum(), -1)
    F = F - F.mean(0)
    U, S, _ = np.linalg.svd(F, full_matrices=False)
    idx = np.flatnonzero(core)
    # two starts: the residual patterns, and the members' places (links lie end to end)
    X0 = seg.points0[core] - seg.points0[core].mean(0)
    starts = [_two_means(U[:, :3] * S[:3]), _two_means(X0 @ np.linalg.svd(X0)[2].T)]
    best = None
    for lab in starts:
        a = np.zeros_like(m)
        a[idx[lab]] = True
        out = _two_motions(P, visible, vis, m, a, core & ~a, cfg)
        if out is not None and (best is None or out[0] < best[0]):
            best = out
    return None if best is None else best[1:]


def _two_motions(P, visible, vis, m, a, b, cfg, rounds: int = 5):
    """Two-motion k-means over the members m from halves a, b -> (cost, a, b, fit_a, fit_b)
    or None when a half falls under ``min_group_size``."""
    need = cfg.min_group_size
    for _ in range(rounds):
        if a.sum() < need or b.sum() < need:
            return None
        fits = [segment.fit_members(P, visible, x, cfg, passes=0) for x in (a, b)]
        ca, cb = (_cost(P, vis, f[0], f[1], f[2], m, cfg) for f in fits)
        a2 = m & (ca <= cb)
        b2 = m & ~a2
        cost = float(np.sum(np.minimum(ca, cb)[m]))
        if np.array_equal(a2, a) and np.array_equal(b2, b):
            break
        a, b = a2, b2
    else:
        if a.sum() < need or b.sum() < need:
            return None
        fits = [segment.fit_members(P, visible, x, cfg, passes=0) for x in (a, b)]
    return cost, a, b, fits[0], fits[1]
