"""The fields behind ``vision.depthcal``: a plane in disparity and the correlation length.

A plane is affine in disparity (d = f b / z), so its robust fit is linear in pixel coordinates;
a Gaussian-smoothed white field of length ℓ has autocovariance A exp(−r²/(4ℓ²)), fitted here to
tiled autocovariances (FFT). Pure NumPy/OpenCV; ``DepthCalError`` names bad input.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from kpservo.rgbd import Intrinsics

# Φ⁻¹(3/4): the MAD of a Gaussian is this many σ.
_MAD_TO_SIGMA = 1.0 / 0.6744897501960817


class DepthCalError(ValueError):
    """Depth frames that cannot be calibrated; the message says what is wrong and what to do."""


# --------------------------------------------------------------------------------------------
# Plane in disparity
# --------------------------------------------------------------------------------------------


def _design(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(K,) centred pixel coordinates -> (K, 3) [u, v, 1] design of the affine disparity."""
    return np.stack([u, v, np.ones_like(u)], axis=1)


def fit_disparity_plane(
    disp: np.ndarray,
    ok: np.ndarray,
    cx: float,
    cy: float,
    *,
    rng: np.random.Generator,
    iters: int = 300,
    quantile: float = 0.5,
    samples: int = 20000,
    outlier_sigmas: float = 5.0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust plane in the disparity domain: d(u, v) = p0 (u − cx) + p1 (v − cy) + p2.

    Least quantile of squares over ``iters`` random 3-pixel hypotheses (scored on up to
    ``samples`` pixels by the ``quantile`` of |residual|), then three rounds of least squares
    on the pixels within ``outlier_sigmas`` robust σ (σ from the inliers' MAD).

    Args:
        disp: (H, W) disparity, pixels. ok: (H, W) bool, the pixels to use.
    Returns:
        p: (3,) float64 plane; inliers: (H, W) bool; sigma: robust σ of the inliers, pixels.
    """
    h, w = disp.shape
    vv, uu = np.nonzero(ok)
    if vv.size < 3:
        raise DepthCalError("fewer than 3 pixels with readings: no plane to fit")
    y = disp[vv, uu].astype(np.float64)
    u, v = uu - cx, vv - cy
    A = _design(u, v)
    sub = rng.choice(y.size, size=min(samples, y.size), replace=False)
    picks = rng.integers(0, y.size, size=(iters, 3))
    M = A[picks]  # (iters, 3, 3)
    good = np.abs(np.linalg.det(M)) > 1e-6 * (w * h)  # collinear triples out
    if not good.any():
        raise DepthCalError("no non-degenerate pixel triple: the readings lie on a line")
    P = np.linalg.solve(M[good], y[picks[good]][..., None])[..., 0]  # (G, 3)
    r = np.abs(y[sub][None, :] - P @ A[sub].T)  # (G, S)
    k = int(quantile * (r.shape[1] - 1))
    score = np.partition(r, k, axis=1)[:, k]
    p = P[int(np.argmin(score))]
    q_to_sigma = 1.0 / _gauss_quantile((1 + quantile) / 2)
    sigma = float(np.min(score)) * q_to_sigma
    inl = np.ones(y.size, bool)
    for _ in range(3):
        res = y - A @ p
        inl = np.abs(res) <= outlier_sigmas * max(sigma, 1e-9)
        if inl.sum() < 3:
            break
        p = np.linalg.lstsq(A[inl], y[inl], rcond=None)[0]
        res = y - A @ p
        sigma = float(np.median(np.abs(res[inl]))) * _MAD_TO_SIGMA
    inliers = np.zeros((h, w), bool)
    inliers[vv[inl], uu[inl]] = True
    return p, inliers, sigma


def _gauss_quantile(p: float) -> float:
    """Φ⁻¹(p) (Acklam's rational approximation is overkill here: bisection on erf)."""
    lo, hi = -10.0, 10.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if 0.5 * (1 + math.erf(mid / math.sqrt(2))) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def plane_geometry(p: np.ndarray, intr: Intrinsics, fb: float) -> dict:
    """The 3-D plane of a disparity plane p (``fit_disparity_plane``).

    1/z = (n_x (u − cx)/fx + n_y (v − cy)/fy + n_z)/h for the plane n·X = h, and d = f b / z,
    so (p0 fx, p1 fy, p2) = f b n / h."""
    g = np.array([p[0] * intr.fx, p[1] * intr.fy, p[2]], np.float64)
    norm = float(np.linalg.norm(g))
    n = g / norm
    return {
        "normal": [float(x) for x in n],
        "distance_m": fb / norm,
        "z_principal_m": fb / float(p[2]) if p[2] > 0 else float("nan"),
        "tilt_deg": math.degrees(math.acos(min(1.0, abs(float(n[2]))))),
    }


# --------------------------------------------------------------------------------------------
# Correlation length
# --------------------------------------------------------------------------------------------


def gaussian_corr_model(r2: np.ndarray, ell: float) -> np.ndarray:
    """Autocorrelation of a Gaussian-smoothed white field of sigma ℓ: exp(−r²/(4ℓ²))
    (the smoothing kernel convolved with itself is a Gaussian of variance 2ℓ²)."""
    return np.exp(-r2 / (4.0 * ell**2))


def fit_corr_length(
    r2: np.ndarray,
    cov: np.ndarray,
    weight: np.ndarray,
    max_lag_px: float,
    init: float | None = None,
) -> tuple[float, float]:
    """Fit C(r) = A exp(−r²/(4ℓ²)) to an autocovariance on the lags 0 < r ≤ min(4ℓ, max_lag).

    Args:
        r2: (L,) squared lags, pixels² (0 allowed: excluded). cov: (L,) autocovariance.
        weight: (L,) weights (pair counts).
        init: a nearby ℓ (the jackknife's full-data fit): search only around it.
    Returns:
        (ℓ pixels, A). A by linear least squares at each ℓ of a log-spaced grid, the best ℓ
        refined on a finer grid and by a parabola through the best three; the fitted range is
        then narrowed to 4ℓ and the fit repeated (at 4ℓ the correlation has fallen to e⁻⁴;
        farther lags carry only noise).
    """

    def best(grid: np.ndarray, x, c, wt) -> float:
        G = gaussian_corr_model(x[None, :], grid[:, None])  # (grid, L)
        gw = G * wt
        a = (gw * c).sum(1) / np.maximum((gw * G).sum(1), 1e-300)
        sse = (((c[None, :] - a[:, None] * G) ** 2) * wt).sum(1)
        i = int(np.argmin(sse))
        if not 0 < i < grid.size - 1:
            return float(grid[i])
        lg = np.log(grid)
        y0, y1, y2 = sse[i - 1 : i + 2]
        den = y0 - 2 * y1 + y2
        step = 0.5 * (y0 - y2) / den if den > 0 else 0.0
        return float(np.exp(lg[i] + np.clip(step, -1, 1) * (lg[i + 1] - lg[i])))

    def lags(r_max: float):
        sel = (r2 > 0) & (r2 <= r_max**2) & (weight > 0)
        if sel.sum() < 3:
            raise DepthCalError("too few autocovariance lags to fit a correlation length")
        return r2[sel], cov[sel], weight[sel]

    if init is None:
        ell = best(np.geomspace(0.2, max_lag_px, 48), *lags(max_lag_px))
        passes = 2
    else:
        ell, passes = float(init), 1
    for _ in range(passes):
        data = lags(float(np.clip(4.0 * ell, 3.0, max_lag_px)))
        ell = best(ell * np.geomspace(0.8, 1.25, 23), *data)
    x, c, wt = lags(float(np.clip(4.0 * ell, 3.0, max_lag_px)))
    g = gaussian_corr_model(x, ell)
    amp = float((g * wt * c).sum() / max(float((g * g * wt).sum()), 1e-300))
    return ell, amp


def _lag_offsets(R: int) -> tuple[np.ndarray, np.ndarray]:
    dy, dx = np.mgrid[-R : R + 1, -R : R + 1]
    return dy, dx


def _tile_edges(n: int, tile: int) -> np.ndarray:
    k = max(1, int(round(n / tile)))
    return np.linspace(0, n, k + 1).astype(int)


def _tile_autocov(
    values: np.ndarray, mask: np.ndarray, ey: np.ndarray, ex: np.ndarray, R: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-tile autocovariance sums of masked fields, lags within each tile only.

    Args:
        values, mask: (F, H, W) fields (float) and their masks (bool), summed over F.
        ey, ex: tile edges along rows and columns.
    Returns:
        num, cnt: (T, 2R+1, 2R+1) float64: Σ m(x) m(x+Δ) f(x) f(x+Δ) and Σ m(x) m(x+Δ).
    """
    th = int(np.max(np.diff(ey)))
    tw = int(np.max(np.diff(ex)))
    sh = (th + R, tw + R)  # zero padding ≥ R: the circular correlation does not wrap
    tiles = [(y0, y1, x0, x1) for y0, y1 in zip(ey[:-1], ey[1:]) for x0, x1 in zip(ex[:-1], ex[1:])]
    iy = np.arange(-R, R + 1) % sh[0]
    ix = np.arange(-R, R + 1) % sh[1]
    num = np.zeros((len(tiles), 2 * R + 1, 2 * R + 1))
    cnt = np.zeros_like(num)
    for f, m in zip(values, mask):
        fm = np.where(m, f, 0.0)
        bf = np.zeros((len(tiles), *sh), np.float32)
        bm = np.zeros((len(tiles), *sh), np.float32)
        for t, (y0, y1, x0, x1) in enumerate(tiles):
            bf[t, : y1 - y0, : x1 - x0] = fm[y0:y1, x0:x1]
            bm[t, : y1 - y0, : x1 - x0] = m[y0:y1, x0:x1]
        for src, dst in ((bf, num), (bm, cnt)):
            F = scipy.fft.rfft2(src)
            ac = scipy.fft.irfft2(F * np.conj(F), s=sh)
            dst += ac[:, iy][:, :, ix]
    return num, np.rint(cnt)


def _radial(num: np.ndarray, cnt: np.ndarray, R: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(2R+1, 2R+1) sums -> per distinct r²: (r2, covariance, pair count)."""
    dy, dx = _lag_offsets(R)
    r2 = (dy**2 + dx**2).ravel()
    keys, inv = np.unique(r2, return_inverse=True)
    n = np.bincount(inv, num.ravel(), keys.size)
    c = np.bincount(inv, cnt.ravel(), keys.size)
    keep = (keys <= R * R) & (c > 0)
    return keys[keep].astype(float), n[keep] / c[keep], c[keep]
