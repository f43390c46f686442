"""Pairwise rigidity of 3-D keypoint tracks, and average-linkage clustering on it (NumPy).

Two points on one rigid body keep their distance: d_ij,k = ‖p_ik − p_jk‖ is constant over k
up to noise (the invariant of rigid motion used for multi-body segmentation, e.g. J. Costeira
and T. Kanade, IJCV 29(3), 1998, for its affine-camera form). With depth noise z (1 + σ e)
along each ray, the first-order variance of d is σ² ((u·p_i)² + (u·p_j)²) + 2 σ_l², u the unit
vector from p_j to p_i (each point moves along itself: δp = σ e p). The test per pair is the
fraction of co-visible frames in which |d − median d| exceeds ``gate`` such standard
deviations: ≈ 0 on one body, the share of frames in which the bodies moved apart otherwise
(not a robust scale: that would ignore a joint that moves in fewer than half the frames).

One gross outlier of point i spoils all its pairs in that frame, rigid ones included; an
observation whose distances to most of its rigid partners (pairs that pass the test) jump at
once is therefore removed and the test run again (``clean_outliers``).
"""

from __future__ import annotations

import numpy as np


def _frame_stats(P: np.ndarray, sigma_rel: float, sigma_lat: float):
    """P: (N, 3) finite -> (d (N, N), σ_d (N, N)) for one frame (module docstring)."""
    gram = P @ P.T
    sq = np.diag(gram)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * gram, 0.0)
    d = np.sqrt(d2)
    inv = 1.0 / np.maximum(d, 1e-9)
    ui = (sq[:, None] - gram) * inv  # u·p_i with u = (p_i − p_j)/d
    uj = (gram - sq[None, :]) * inv  # u·p_j
    var = sigma_rel**2 * (ui * ui + uj * uj) + 2.0 * sigma_lat**2
    return d, np.sqrt(var)


def normalised_deviations(
    P: np.ndarray, visible: np.ndarray, sigma_rel: float, sigma_lat: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame deviation of every pair's distance from its median, in noise units.

    P: (T, N, 3) metres; visible: (T, N) bool -> (e (T, N, N) float32, NaN where the pair is
    not co-visible; common (N, N) int, co-visible frame counts).
    """
    T, N, _ = P.shape
    D = np.full((T, N, N), np.nan, np.float32)
    S = np.ones((T, N, N), np.float32)
    for k in range(T):
        Pk = np.where(visible[k][:, None], P[k], 0.0)
        d, s = _frame_stats(Pk, sigma_rel, sigma_lat)
        both = visible[k][:, None] & visible[k][None, :]
        D[k] = np.where(both, d, np.nan)
        S[k] = s
    common = np.sum(~np.isnan(D), axis=0)
    # NaN sorts last, so the median of the c finite entries sits at (c − 1) // 2 (lower one).
    Ds = np.sort(D, axis=0)
    mid = np.clip((common - 1) // 2, 0, T - 1)
    med = np.take_along_axis(Ds, mid[None], axis=0)[0]
    return (D - med[None]) / S, common


def exceedance(e: np.ndarray, common: np.ndarray, gate: float, min_common: int) -> np.ndarray:
    """(N, N) fraction of co-visible frames with |e| > gate; NaN below ``min_common`` frames."""
    over = np.sum(np.abs(np.nan_to_num(e, nan=0.0)) > gate, axis=0)
    frac = over / np.maximum(common, 1)
    return np.where(common >= min_common, frac, np.nan)


def clean_outliers(
    e: np.ndarray, x: np.ndarray, gate: float, partner_max: float, min_partners: int = 3
) -> np.ndarray:
    """(T, N) bool: observations whose distances to most rigid partners jump at once.

    e: (T, N, N) deviations; x: (N, N) exceedance. Partners of i: j ≠ i with x_ij ≤
    ``partner_max``. An observation (i, k) is an outlier when more than half of its co-visible
    partners deviate by more than ``gate`` in frame k (a body motion moves none of them).
    """
    N = x.shape[0]
    partner = np.nan_to_num(x, nan=1.0) <= partner_max
    partner[np.arange(N), np.arange(N)] = False
    seen = ~np.isnan(e) & partner[None]
    jumped = seen & (np.abs(np.nan_to_num(e, nan=0.0)) > gate)
    n_seen = seen.sum(axis=2)
    return (n_seen >= min_partners) & (jumped.sum(axis=2) * 2 > n_seen)


def average_linkage(D: np.ndarray, threshold: float) -> np.ndarray:
    """Agglomerative clustering with average linkage (UPGMA), unknown pairs left out.

    D: (N, N) symmetric dissimilarity, NaN = unknown. Clusters merge while the mean of the
    known dissimilarities between them is ≤ ``threshold`` (R. R. Sokal and C. D. Michener,
    1958: the mean over all cross pairs). Pairs with no known entry never merge.
    -> (N,) int cluster labels 0..C−1, numbered by first member.
    """
    N = D.shape[0]
    known = ~np.isnan(D)
    S = np.where(known, D, 0.0).astype(np.float64)  # sums of known cross dissimilarities
    K = known.astype(np.float64)  # their counts
    np.fill_diagonal(S, 0.0)
    np.fill_diagonal(K, 0.0)
    active = np.ones(N, bool)
    owner = np.arange(N)
    while True:
        mean = np.where(K > 0, S / np.maximum(K, 1), np.inf)
        mean[~active] = np.inf
        mean[:, ~active] = np.inf
        np.fill_diagonal(mean, np.inf)
        flat = int(np.argmin(mean))
        a, b = divmod(flat, N)
        if not mean[a, b] <= threshold:
            break
        S[a] += S[b]
        K[a] += K[b]
        S[:, a] = S[a]
        K[:, a] = K[a]
        S[a, a] = K[a, a] = 0.0
        active[b] = False
        owner[owner == b] = a
    _, labels = np.unique(owner, return_inverse=True)
    return labels.astype(int)
