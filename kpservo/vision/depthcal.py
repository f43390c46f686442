"""Depth-noise calibration of a stereo camera from still frames of a textured plane.

The model fitted is the sim's stereo depth model (``kpservo.sim.render.DepthNoise``, kind
"stereo"): in the disparity d = f b / z (f the depth image's fx, b the baseline),

    d' = d + σ_d (√s e_static + √(1 − s) e_frame),      z' = (1 + β) f b / d',

with e_static (fixed in image coordinates) and e_frame (new every frame) unit-std
Gaussian-smoothed white fields of length ℓ (autocorrelation exp(−r²/(4ℓ²))), plus holes.

From N depth frames (N, H, W) of a still plane, ``fit_depth_noise``:

1. converts every reading to disparity and takes the per-pixel temporal median;
2. fits the plane robustly (least-quantile-of-squares RANSAC, then least squares on the
   inliers): a plane is exactly affine in disparity, d(u, v) = a (u − cx) + b (v − cy) + c, so
   the fit is linear in pixel coordinates and needs no depth-dependent weighting;
3. masks what is not plane noise: pixels off the plane (beyond ``outlier_sigmas`` robust σ)
   and a band of ``edge_erode_px`` around them (flying pixels at depth edges), single readings
   beyond ``outlier_sigmas`` MAD-σ of the per-pixel jitter (flying pixels, speckles), pixels
   whose temporal mean is a spatial outlier; refits the plane on the masked temporal mean;
4. splits the variance: jitter σ_j² = pooled per-pixel temporal variance; static
   σ_s² = spatial variance of the per-pixel temporal mean − σ_j² ⟨1/n_p⟩; σ_d² = σ_s² + σ_j²,
   s = σ_s² / σ_d² (a known depth quantum Δ, e.g. 1 mm of a uint16-mm recording, adds the
   white variance (Δ f b / z²)²/12 to each reading, removed from σ_j²);
5. fits ℓ to the spatial autocovariance of the static field (the temporal mean), of the
   jitter fields, and of their sum (the one ℓ written to the configs): C(r) = A exp(−r²/(4ℓ²))
   on the lags 0 < r ≤ min(4ℓ, max_lag_px), A and ℓ by least squares (lag 0 excluded: the
   share of C(0) above A is uncorrelated noise, reported as ``white_share``);
6. the scale bias β only against a known distance (the true z at the principal point):
   β = z_fit(cx, cy)/z_true − 1; without one it is not measured (a plane's distance and the
   scale are not separable);
7. uncertainties: delete-one-tile jackknife over a grid of ``tile_px`` image tiles (tiles ≫ ℓ,
   so they are near independent): every figure is recomputed from the sums without one tile.

Bad input raises :class:`DepthCalError` naming what is wrong: too few frames, no readings,
no plane (too few pixels on one plane, a residual too large for stereo noise, or structure
much larger than the noise's correlation length), a scene that moved (per-frame plane changes
beyond what the measured jitter explains), a correlation length outside the measured lags,
and any non-finite figure. Pure NumPy/OpenCV, no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import cv2
import numpy as np

from kpservo.rgbd import Intrinsics
from kpservo.vision.depthfields import (  # noqa: F401  (re-exported)
    DepthCalError,
    _design,
    _radial,
    _tile_autocov,
    _tile_edges,
    fit_corr_length,
    fit_disparity_plane,
    gaussian_corr_model,
    plane_geometry,
)

# Φ⁻¹(3/4): the MAD of a Gaussian is this many σ.
_MAD_TO_SIGMA = 1.0 / 0.6744897501960817


@dataclasses.dataclass(frozen=True)
class DepthCalConfig:
    """Settings of ``fit_depth_noise`` (every field has a reason; change them rarely).

    Attributes:
        baseline_m: stereo baseline b, metres (OAK-D Pro: 7.5 cm).
        min_frames: fewer frames cannot separate static from jitter (the jitter's share of the
            temporal mean, σ_j²/N, must be small and well known).
        min_valid_share: a pixel is used when it has a reading in this share of the frames.
        ransac_iters: random 3-pixel plane hypotheses.
        ransac_quantile: the residual quantile each hypothesis is scored by (least quantile of
            squares: the plane must cover at least this share of the readings).
        ransac_samples: pixels the hypotheses are scored on (a random subset: speed).
        outlier_sigmas: masking threshold, robust σ (5: a Gaussian loses 6e-7 of its mass).
        edge_erode_px: pixels dropped around anything that is not the plane (flying pixels
            fill a band of a few pixels at depth edges).
        min_plane_share: the plane must hold this share of the pixels that have readings.
        max_sigma_px: a residual σ above this (disparity pixels) is not stereo noise on a
            plane (SGBM-class matchers: 0.05–0.3 px on texture).
        smooth_corr: structure wider than this many jitter correlation lengths (Gaussian σ)
            is "large-scale".
        max_large_share: refuse when more than this share of the static residual variance is
            large-scale (a curved or wavy surface, several surfaces, a warped camera).
        max_corr_ratio: refuse when the static and jitter correlation lengths differ by more
            than this factor (the model has one ℓ; on a flat target they agree within ~5 %).
        motion_sigmas: refuse when per-frame plane changes beyond the jitter's own exceed this
            fraction of the per-pixel jitter σ (they would inflate σ_j² by its square).
        remove_frame_planes: subtract each frame's own plane change (tolerates slow drift of
            camera or target, and frame-global offsets; removes a negligible ~3·4πℓ²/area of
            the jitter variance).
        tile_px: jackknife tile size, pixels (≫ ℓ).
        corr_frames: frames whose jitter fields enter the autocovariance (speed).
        max_lag_px: largest autocovariance lag, pixels (ℓ is resolved up to ~max_lag/2.5).
        seed: the RANSAC draws.
    """

    baseline_m: float = 0.075
    min_frames: int = 10
    min_valid_share: float = 0.5
    ransac_iters: int = 300
    ransac_quantile: float = 0.5
    ransac_samples: int = 20000
    outlier_sigmas: float = 5.0
    edge_erode_px: int = 4
    min_plane_share: float = 0.6
    max_sigma_px: float = 1.0
    smooth_corr: float = 3.0
    max_large_share: float = 0.5
    max_corr_ratio: float = 1.5
    motion_sigmas: float = 0.3
    remove_frame_planes: bool = False
    tile_px: int = 80
    max_lag_px: int = 40
    corr_frames: int = 12
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.baseline_m > 0 and math.isfinite(self.baseline_m)):
            raise ValueError(f"baseline_m must be positive and finite, got {self.baseline_m}")
        if self.min_frames < 3:
            raise ValueError(f"min_frames must be >= 3, got {self.min_frames}")
        if not 0 < self.ransac_quantile < 1 or not 0 < self.min_plane_share <= 1:
            raise ValueError("ransac_quantile and min_plane_share must lie in (0, 1)")
        if self.max_lag_px < 4 or self.tile_px < 2 * self.max_lag_px:
            raise ValueError(
                f"need max_lag_px >= 4 and tile_px >= 2 max_lag_px, got {self.max_lag_px}, "
                f"{self.tile_px}"
            )


@dataclasses.dataclass(frozen=True)
class DepthCalibration:
    """What ``fit_depth_noise`` measured. ``*_se``: jackknife standard errors (same units).

    Attributes:
        num_frames: N.
        focal_px, baseline_m: f (the depth image's fx) and b that define the disparity.
        sigma_d_px: σ_d, total disparity noise, pixels (scaled by 1 + β when β is measured).
        static_fraction: s, share of σ_d² fixed in image coordinates.
        sigma_static_px, sigma_jitter_px: √(s) σ_d and √(1 − s) σ_d.
        corr_px: ℓ of the total error (static + jitter autocovariance), pixels.
        corr_static_px, corr_jitter_px: ℓ of each part alone.
        white_share: share of the error variance uncorrelated between neighbours.
        scale_bias: β, or None when no true distance was given.
        hole_rate: share of readings that are 0/NaN, over the pixels read at least once
            (pixels never read: ``masks["never_read_pixels_share"]``).
        plane: the fitted plane (normal, distance, z at the principal point, tilt, z range).
        masks: shares of the data each step kept or dropped.
        checks: the figures the refusals were decided on.
        se: standard errors by field name.
    """

    num_frames: int
    focal_px: float
    baseline_m: float
    sigma_d_px: float
    static_fraction: float
    sigma_static_px: float
    sigma_jitter_px: float
    corr_px: float
    corr_static_px: float
    corr_jitter_px: float
    white_share: float
    scale_bias: float | None
    hole_rate: float
    plane: dict
    masks: dict
    checks: dict
    se: dict

    @property
    def sigma_z_rel_at_1m(self) -> float:
        """σ_z/z at 1 m, σ_d/(f b): the depth-noise figure of the stereo model at one metre."""
        return self.sigma_d_px / (self.focal_px * self.baseline_m)

    def to_dict(self) -> dict:
        """Plain JSON-safe values: a figure that could not be measured (e.g. the static ℓ
        when there is no static part, a jackknife error with too few tiles) is None, never
        NaN."""

        def clean(x):
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, list | tuple):
                return [clean(v) for v in x]
            if isinstance(x, bool | int | str) or x is None:
                return x
            x = float(x)
            return x if math.isfinite(x) else None

        out = clean(dataclasses.asdict(self))
        out["sigma_z_rel_at_1m"] = self.sigma_z_rel_at_1m
        return out


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------


def _masked_median(x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(F, K) values with NaN where missing, (K,) counts of the others -> (K,) medians
    (a sort with NaN last; np.nanmedian is several times slower)."""
    srt = np.sort(x, axis=0)  # NaN sort to the end
    lo = np.take_along_axis(srt, ((n - 1) // 2)[None], 0)[0]
    hi = np.take_along_axis(srt, (n // 2)[None], 0)[0]
    return 0.5 * (lo + hi)


def _frame_planes(
    field: np.ndarray, mask: np.ndarray, u: np.ndarray, v: np.ndarray, stride: int = 2
) -> np.ndarray:
    """(F, H, W) masked fields -> (F, 3) least-squares affine plane p of each frame,
    field ≈ p0 u + p1 v + p2, fitted on every ``stride``-th pixel (speed)."""
    f = field[:, ::stride, ::stride].reshape(field.shape[0], -1).astype(np.float64)
    m = mask[:, ::stride, ::stride].reshape(mask.shape[0], -1).astype(np.float64)
    a = _design(u[::stride, ::stride].ravel(), v[::stride, ::stride].ravel())  # (P, 3)
    aa = np.einsum("pi,pj->pij", a, a).reshape(-1, 9)
    ata = (m @ aa).reshape(-1, 3, 3)
    aty = (m * f) @ a
    ok = np.linalg.det(ata) > 1e-9
    out = np.zeros((field.shape[0], 3))
    out[ok] = np.linalg.solve(ata[ok], aty[ok][..., None])[..., 0]
    return out


def _check_corr_range(name: str, ell: float, R: int) -> None:
    """A correlation length must lie within what lags up to R px resolve."""
    if not 0.5 <= ell <= R / 2.0:
        raise DepthCalError(
            f"{name} = {ell:.3g} px lies outside what lags up to {R} px resolve "
            f"(0.5 to {R / 2:g} px); raise max_lag_px (and tile_px) for a wider correlation"
        )


def fit_depth_noise(
    depths: np.ndarray,
    intrinsics: Intrinsics,
    config: DepthCalConfig = DepthCalConfig(),
    *,
    plane_distance_m: float | None = None,
    depth_quantum_m: float = 0.0,
    progress: Callable[[str, int, int], None] | None = None,
) -> DepthCalibration:
    """Fit the stereo depth model to still frames of a textured plane (module docstring).

    Args:
        depths: (N, H, W) float metres, 0 or NaN = no reading (non-finite and ≤ 0 are holes).
        intrinsics: of the depth image (f = fx defines the disparity, (cx, cy) the centre).
        plane_distance_m: the true depth z of the plane at the principal point, if known
            (measured independently); gives the scale bias β.
        depth_quantum_m: step of the stored depth (1e-3 for uint16 millimetres; 0: none).
        progress: optional ``progress(stage, k, n)`` callback.
    Returns:
        DepthCalibration. Raises DepthCalError on input that cannot be calibrated.
    """
    cfg = config
    say = progress or (lambda stage, k, n: None)
    D = np.asarray(depths)
    if D.ndim != 3:
        raise DepthCalError(f"depths must be (N, H, W) frames, got shape {D.shape}")
    n_fr, h, w = D.shape
    if (w, h) != (intrinsics.width, intrinsics.height):
        raise DepthCalError(
            f"frames are {w}x{h} but the intrinsics say {intrinsics.width}x{intrinsics.height}"
        )
    if n_fr < cfg.min_frames:
        raise DepthCalError(
            f"{n_fr} frames: at least {cfg.min_frames} still frames are needed to separate the "
            "static error from the per-frame jitter (30 or more recommended)"
        )
    if not depth_quantum_m >= 0:
        raise DepthCalError(f"depth_quantum_m must be >= 0, got {depth_quantum_m}")
    if plane_distance_m is not None and not (0 < plane_distance_m < math.inf):
        raise DepthCalError(f"plane_distance_m must be positive, got {plane_distance_m}")
    fb = float(intrinsics.fx) * cfg.baseline_m
    D = D.astype(np.float32, copy=False)
    valid = np.isfinite(D) & (D > 0)
    n_valid = valid.sum(0)
    # Holes are counted where the camera reads at all: a pixel never read in N frames is
    # outside the stereo overlap (the OAK-D's band on one side) or off the target, not a hole.
    seen = n_valid > 0
    hole_rate = float((n_fr - n_valid[seen]).sum() / max(n_fr * int(seen.sum()), 1))
    if not valid.any():
        raise DepthCalError(
            f"no depth reading in any of the {n_fr} frames (all 0/NaN): is the stereo stream "
            "on, the target within range and textured (or the IR projector on)?"
        )
    disp = np.where(valid, fb / np.where(valid, D, 1.0), np.nan).astype(np.float32)
    enough = n_valid >= max(3, math.ceil(cfg.min_valid_share * n_fr))
    if enough.sum() < 0.05 * h * w:
        raise DepthCalError(
            f"only {enough.mean():.1%} of the pixels have a reading in at least "
            f"{cfg.min_valid_share:.0%} of the frames (holes: {hole_rate:.1%}): nothing to "
            "calibrate on; light or texture the plane, or bring it into the camera's range"
        )
    say("fit", 1, 5)
    med = np.full((h, w), np.nan, np.float32)
    med[enough] = _masked_median(disp[:, enough], n_valid[enough])
    cx, cy = float(intrinsics.cx), float(intrinsics.cy)
    rng = np.random.default_rng(cfg.seed)
    p, inl, sigma0 = fit_disparity_plane(
        np.nan_to_num(med), enough, cx, cy, rng=rng, iters=cfg.ransac_iters,
        quantile=cfg.ransac_quantile, samples=cfg.ransac_samples,
        outlier_sigmas=cfg.outlier_sigmas,
    )  # fmt: skip
    plane_share = float(inl.sum() / max(enough.sum(), 1))
    if plane_share < cfg.min_plane_share:
        raise DepthCalError(
            f"no plane: the best plane holds {plane_share:.0%} of the pixels with readings "
            f"(need {cfg.min_plane_share:.0%}); point the camera at one flat textured surface "
            "that fills most of the view"
        )
    if not sigma0 <= cfg.max_sigma_px:
        raise DepthCalError(
            f"no plane: the residual about the best plane is {sigma0:.3g} px (disparity), "
            f"above {cfg.max_sigma_px} px for stereo noise on a flat surface; is the target "
            "flat, and the right camera/baseline given?"
        )
    # Off-plane pixels and a band around them (flying pixels at edges) are out.
    k = 2 * cfg.edge_erode_px + 1
    plane_mask = cv2.erode(inl.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    vv, uu = np.mgrid[0:h, 0:w]
    u, v = (uu - cx).astype(np.float64), (vv - cy).astype(np.float64)
    plane0 = (p[0] * u + p[1] * v + p[2]).astype(np.float32)
    e = disp - plane0[None]  # NaN where no reading
    M = valid & plane_mask[None]
    # Single readings far from their pixel's median: flying pixels, speckles.
    r = e - (med - plane0)[None]
    r_abs = np.abs(r[M])
    sig_j0 = float(np.median(r_abs)) * _MAD_TO_SIGMA if r_abs.size else 0.0
    if not sig_j0 > 0:
        raise DepthCalError(
            "the readings do not change between frames (zero jitter): frames repeated, or "
            "depth post-processing holds the output; record live frames"
        )
    spikes = M & ~(np.abs(np.nan_to_num(r)) <= cfg.outlier_sigmas * sig_j0)
    M &= ~spikes
    say("fit", 2, 5)
    # The plane again, by least squares on the masked temporal mean.
    n_p = M.sum(0)
    keep = n_p >= 2
    dbar = np.where(keep, np.where(M, disp, 0).sum(0, dtype=np.float64) / np.maximum(n_p, 1), 0)
    A = _design(u[keep], v[keep])
    p = np.linalg.lstsq(A, dbar[keep], rcond=None)[0]
    plane = p[0] * u + p[1] * v + p[2]
    e = np.where(M, disp - plane.astype(np.float32)[None], np.float32(0))
    ebar = np.where(keep, e.sum(0) / np.maximum(n_p, 1), 0.0)
    # Pixels whose mean is a spatial outlier (a stuck or mismatched patch).
    s_bar = float(np.median(np.abs(ebar[keep]))) * _MAD_TO_SIGMA
    bad_px = keep & ~(np.abs(ebar) <= cfg.outlier_sigmas * max(s_bar, 1e-12))
    M &= ~bad_px[None]
    n_p = M.sum(0)
    keep = n_p >= 2
    e = np.where(M, e, np.float32(0))
    ebar = np.where(keep, e.sum(0, dtype=np.float64) / np.maximum(n_p, 1), 0.0)
    jit = np.where(M, e - ebar.astype(np.float32)[None], np.float32(0))
    del e
    # Per-frame plane changes: motion (or frame-global offsets) beyond the jitter fields'.
    say("fit", 3, 5)
    fp = _frame_planes(jit, M, u, v)  # (N, 3)
    a_keep = _design(u[keep], v[keep])
    frame_plane_var = float(np.einsum("ki,ij,kj->", fp, a_keep.T @ a_keep, fp)) / (
        n_fr * a_keep.shape[0]
    )
    # The jitter without each frame's plane change: its ℓ and σ are what the motion check
    # compares against (motion would otherwise pass for a wide, strong jitter).
    jit_fp = np.empty_like(jit)
    for k_ in range(n_fr):
        change = (fp[k_, 0] * u + fp[k_, 1] * v + fp[k_, 2]).astype(np.float32)
        jit_fp[k_] = np.where(M[k_], jit[k_] - change, np.float32(0))
    var_j_fp = float(np.einsum("khw,khw->", jit_fp, jit_fp, dtype=np.float64)) / max(
        float(np.where(keep, n_p - 1, 0).sum()), 1.0
    )
    if cfg.remove_frame_planes:
        jit = jit_fp
    # Variance split (pooled over pixels).
    q_var = np.zeros((h, w))
    if depth_quantum_m > 0:
        q_var = (depth_quantum_m * plane**2 / fb) ** 2 / 12.0  # (Δ f b / z²)² / 12 in px²
    nm1 = np.where(keep, n_p - 1, 0).astype(np.float64)
    ss = np.einsum("khw,khw->hw", jit, jit, dtype=np.float64)
    kf = keep.astype(np.float64)
    inv_n = np.where(keep, 1.0 / np.maximum(n_p, 1), 0.0)
    ey, ex = _tile_edges(h, cfg.tile_px), _tile_edges(w, cfg.tile_px)
    R = int(cfg.max_lag_px)

    def tile_sum(a: np.ndarray) -> np.ndarray:
        out = np.add.reduceat(np.add.reduceat(a, ey[:-1], axis=0), ex[:-1], axis=1)
        return out.ravel()

    sums = {
        "P": tile_sum(kf),
        "nm1": tile_sum(nm1),
        "ss": tile_sum(ss),
        "s1": tile_sum(ebar * kf),
        "s2": tile_sum(ebar**2 * kf),
        "inv_n": tile_sum(inv_n),
        "q": tile_sum(q_var * nm1),
        "zeros": tile_sum(np.where(seen, n_fr - n_valid, 0).astype(np.float64)),
        "pix": tile_sum(seen.astype(np.float64)),
    }
    # Normal equations of the final plane per tile (scale bias and its jackknife).
    basis = (u, v, np.ones_like(u))
    for i in range(3):
        sums[f"aty{i}"] = tile_sum(basis[i] * kf * dbar)
        for j in range(i, 3):
            sums[f"ata{i}{j}"] = tile_sum(basis[i] * basis[j] * kf)
    say("fit", 4, 5)
    num_s, cnt_s = _tile_autocov(ebar[None], keep[None], ey, ex, R)
    # The jitter's ℓ is measured on up to ``corr_frames`` frames: each frame is a new field,
    # so a dozen already pin ℓ far tighter than the static field's one realisation does.
    pick = np.linspace(0, n_fr - 1, min(n_fr, cfg.corr_frames)).round().astype(int)
    num_j, cnt_j = _tile_autocov(jit_fp[pick], M[pick], ey, ex, R)
    T = sums["P"].size

    def estimate(drop: int | None, near: dict | None = None) -> dict:
        def tot(a):
            return a.sum(0) - (a[drop] if drop is not None else 0)

        S = {k_: tot(v_) for k_, v_ in sums.items()}
        if not S["P"] > 0 or not S["nm1"] > 0:
            raise DepthCalError("no pixel of the plane kept two readings: nothing to measure")
        var_j_meas = S["ss"] / S["nm1"]
        var_mean = S["s2"] / S["P"] - (S["s1"] / S["P"]) ** 2
        var_s = var_mean - var_j_meas * S["inv_n"] / S["P"]
        var_j = var_j_meas - S["q"] / S["nm1"]
        var_s, var_j = max(var_s, 0.0), max(var_j, 0.0)
        var_d = var_s + var_j
        cs = _radial(tot(num_s), tot(cnt_s), R)
        cj = _radial(tot(num_j), tot(cnt_j), R)
        near = near or {}

        def init(key):
            v_ = near.get(key)
            return v_ if v_ is not None and math.isfinite(v_) else None

        ell_s = fit_corr_length(*cs, R, init("corr_static_px"))[0] if var_s > 0 else math.nan
        ell_j, amp_j = fit_corr_length(*cj, R, init("corr_jitter_px"))
        # The sum of the two covariances, on the lags both have.
        r2, i_s, i_j = np.intersect1d(cs[0], cj[0], return_indices=True)
        c_tot = cs[1][i_s] + cj[1][i_j]
        w_tot = np.minimum(cs[2][i_s], cj[2][i_j])
        ell, amp = fit_corr_length(r2, c_tot, w_tot, R, init("corr_px"))
        c0 = c_tot[r2 == 0][0] - S["q"] / S["nm1"] if (r2 == 0).any() else float("nan")
        ata = np.array([[S["ata00"], S["ata01"], S["ata02"]], [S["ata01"], S["ata11"],
                        S["ata12"]], [S["ata02"], S["ata12"], S["ata22"]]])  # fmt: skip
        pc = np.linalg.solve(ata, np.array([S["aty0"], S["aty1"], S["aty2"]]))
        z_c = fb / pc[2]
        beta = z_c / plane_distance_m - 1.0 if plane_distance_m is not None else None
        scale = 1.0 + beta if beta is not None else 1.0  # d_meas = d' / (1 + β)
        return {
            "sigma_d_px": math.sqrt(var_d) * scale,
            "static_fraction": var_s / var_d if var_d > 0 else float("nan"),
            "sigma_static_px": math.sqrt(var_s) * scale,
            "sigma_jitter_px": math.sqrt(var_j) * scale,
            "corr_px": ell,
            "corr_static_px": ell_s,
            "corr_jitter_px": ell_j,
            "white_share": float(np.clip(1.0 - amp / c0, 0.0, 1.0)) if c0 > 0 else float("nan"),
            "scale_bias": beta,
            "hole_rate": S["zeros"] / (S["pix"] * n_fr),
            "z_centre_m": z_c,
            "var_j_meas": var_j_meas,
            "amp_j": amp_j,
        }

    full = estimate(None)
    if not full["sigma_d_px"] > 0:
        raise DepthCalError("no measurable depth noise on the plane (σ_d = 0)")
    # Motion: the jitter fields' own per-frame plane variance is ~3 σ_j² (4πℓ²/area).
    area = float(keep.sum())
    ell_j = float(np.clip(full["corr_jitter_px"], 0.5, R / 2.0))
    expect = 3.0 * var_j_fp * min(1.0, 4 * math.pi * ell_j**2 / area) * (1 - 1 / n_fr)
    excess = frame_plane_var - expect
    if not cfg.remove_frame_planes and excess > cfg.motion_sigmas**2 * var_j_fp:
        raise DepthCalError(
            f"the scene moved between frames: per-frame plane changes of "
            f"{math.sqrt(frame_plane_var):.3g} px RMS (disparity), the jitter explains "
            f"{math.sqrt(expect):.3g} px (jitter {math.sqrt(var_j_fp):.3g} px per pixel); hold "
            "camera and plane still (a tripod, nobody touching either), let the camera warm "
            "up, or allow slow drift (remove_frame_planes / --allow-drift)"
        )
    _check_corr_range("corr_jitter_px", full["corr_jitter_px"], R)
    # Structure far wider than the noise's correlation is the surface, not the camera's noise:
    # a Gaussian-smoothed field of length ℓ keeps ℓ²/(ℓ² + L²) of its variance under a blur of
    # L = smooth_corr ℓ (10 % at 3ℓ); a wave or a bend keeps most of its own.
    smooth_px = cfg.smooth_corr * full["corr_jitter_px"]
    lp_num = cv2.GaussianBlur((ebar * kf).astype(np.float32), (0, 0), smooth_px)
    lp_den = cv2.GaussianBlur(kf.astype(np.float32), (0, 0), smooth_px)
    lp = np.where(lp_den > 0.05, lp_num / np.maximum(lp_den, 1e-6), 0.0)
    large_share = float((lp[keep] ** 2).sum() / max(float((ebar[keep] ** 2).sum()), 1e-300))
    ratio = full["corr_static_px"] / full["corr_jitter_px"]
    if large_share > cfg.max_large_share or (
        math.isfinite(ratio) and not 1 / cfg.max_corr_ratio <= ratio <= cfg.max_corr_ratio
    ):
        raise DepthCalError(
            f"no plane: the static residual is correlated over {full['corr_static_px']:.3g} px "
            f"but the jitter over {full['corr_jitter_px']:.3g} px, and {large_share:.0%} of it "
            f"varies over more than {smooth_px:.0f} px (a curved or wavy surface, several "
            "surfaces, or a warped depth map; the stereo model has no such term): use one "
            "flat, rigid target"
        )
    _check_corr_range("corr_px", full["corr_px"], R)
    say("fit", 5, 5)
    jack = [estimate(t, full) for t in range(T)] if T >= 4 else []
    keys = ["sigma_d_px", "static_fraction", "sigma_static_px", "sigma_jitter_px", "corr_px",
            "corr_static_px", "corr_jitter_px", "white_share", "hole_rate",
            "z_centre_m"]  # fmt: skip
    if plane_distance_m is not None:
        keys.append("scale_bias")
    se = {}
    for key in keys:
        vals = np.array([j[key] for j in jack], float)
        ok = np.isfinite(vals)
        se[key] = (
            float(math.sqrt((ok.sum() - 1) / ok.sum() * ((vals[ok] - vals[ok].mean()) ** 2).sum()))
            if ok.sum() >= 4
            else float("nan")
        )
    geom = plane_geometry(p, intrinsics, fb)
    z_img = fb / plane[keep]
    geom.update(z_min_m=float(z_img.min()), z_max_m=float(z_img.max()))
    geom["z_principal_m"] = full["z_centre_m"]
    masks = {
        "plane_share": plane_share,
        "used_pixels_share": float(keep.mean()),
        "used_readings_share": float(M.sum() / valid.sum()),
        "spike_readings_share": float(spikes.sum() / valid.sum()),
        "outlier_pixels_share": float(bad_px.sum() / max(float(enough.sum()), 1)),
        "never_read_pixels_share": float(1.0 - seen.mean()),
    }
    checks = {
        "plane_residual_sigma_px": sigma0,
        "frame_plane_rms_px": math.sqrt(frame_plane_var),
        "frame_plane_expected_rms_px": math.sqrt(expect),
        "large_scale_share": large_share,
        "jitter_without_frame_planes_px": math.sqrt(var_j_fp),
        "frame_planes_removed": bool(cfg.remove_frame_planes),
        "depth_quantum_m": float(depth_quantum_m),
        "jackknife_tiles": int(T),
    }
    result = DepthCalibration(
        num_frames=int(n_fr),
        focal_px=float(intrinsics.fx),
        baseline_m=cfg.baseline_m,
        sigma_d_px=full["sigma_d_px"],
        static_fraction=full["static_fraction"],
        sigma_static_px=full["sigma_static_px"],
        sigma_jitter_px=full["sigma_jitter_px"],
        corr_px=full["corr_px"],
        corr_static_px=full["corr_static_px"],
        corr_jitter_px=full["corr_jitter_px"],
        white_share=full["white_share"],
        scale_bias=full["scale_bias"],
        hole_rate=float(hole_rate),
        plane=geom,
        masks=masks,
        checks=checks,
        se=se,
    )
    _check_finite(result)
    return result


def _check_finite(cal: DepthCalibration) -> None:
    """Never hand back a silent NaN: every figure that the configs take must be finite."""
    need = {"sigma_d_px": cal.sigma_d_px, "static_fraction": cal.static_fraction,
            "corr_px": cal.corr_px, "hole_rate": cal.hole_rate}  # fmt: skip
    if cal.scale_bias is not None:
        need["scale_bias"] = cal.scale_bias
    bad = [k for k, v in need.items() if not math.isfinite(v)]
    if bad:
        raise DepthCalError(f"the fit gave non-finite {bad}; the frames do not fit the model")
