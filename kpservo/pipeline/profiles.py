"""Tracker profiles (conf/profile/<name>.yaml) measured against ground truth at pixel level.

The keypoint-level observation model (``kpservo.sim.observe.TrackerProfile``) is only as good
as its parameters. Here the real trackers and matchers run on rendered T-shape sequences whose
true body pose is known, and every report is scored against where its body point really is:

- a *tracker* (LK, anchored LK) is seeded on a grid inside the top face in I_0 and followed
  frame to frame;
- a *matcher* (SIFT, XFeat, XFeat + RotRef) detects in I_0 (inside the top face) and is matched
  against every sampled frame I_k independently, as re-identification does.

Either way each I_0 keypoint is back-projected onto the top face with the true pose at frame 0
(ray ∩ plane z_B = thickness) to the body point it shows, and that point's true projection in
frame k is the ground truth of the report for that keypoint in frame k. Frame 0 itself is the
reference and is never scored.

From the errors (``estimate_profile``):

- ``pixel_sigma_px``: 1.4826 · median |e| per coordinate over inliers (|e| ≤ ``outlier_px``),
  a robust σ that keeps any bias (the model's noise is zero-mean; a drifting tracker's bias
  shows up as noise, and the bias is reported beside it);
- ``outlier_rate``: fraction of reports with |e| > ``outlier_px``; ``outlier_radius_px`` from
  their mean squared jump under the model's uniform-annulus law (E r² = (r_min² + r_max²)/2);
- missing reports (not reported, or no depth reading, while the point is in view): the model
  says a point is missing when its two-state Markov chain is occluded (start s, end e per
  frame) or an i.i.d. dropout (d) hits it. (s, e, d) are fitted by maximum likelihood of that
  hidden Markov model over every point's sequence (forward algorithm; frame 0, the reference,
  starts visible), so censored bursts count and a tracker whose lost points never return gets
  e ≈ 0. Run-length counts (isolated gaps, bursts of ≥ 2 frames) are reported beside it;
- ``depth_sigma_rel``: 1.4826 · MAD of z_read / z_true − 1 over inliers, where z_read is read
  from the noisy depth map with the pipeline's depth sampling (5×5 median) and z_true from the
  clean map at the same pixel: the depth noise the pose estimator really sees.

Rates are per scored frame; a method scored every ``stride`` control steps has its burst rates
converted to per step to first order (mean burst length × stride, start rate / stride).

NumPy + OpenCV (and the trackers/matchers under test), no JAX code. ``record_profile_sequence``
records one rendered sequence for every probe; ``estimate_profile`` turns the records into
TrackerProfile fields; ``profile_yaml`` writes them (read back by
``kpservo.batch.ablation.load_profile``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

from kpservo.geometry.pinhole import project_points
from kpservo.pipeline.profile_probes import MatcherProbe, RotRefProbe, TrackerProbe

__all__ = ["MatcherProbe", "RotRefProbe", "TrackerProbe"]  # re-exported: the probes' module

# Fields of kpservo.sim.observe.TrackerProfile that a profile file sets.
PROFILE_FIELDS = (
    "pixel_sigma_px",
    "depth_sigma_rel",
    "depth_corr_weight",
    "depth_corr_px",
    "outlier_rate",
    "outlier_radius_px",
    "dropout_rate",
    "burst_start_rate",
    "burst_end_rate",
    "depth_disparity_sigma_px",
    "depth_baseline_m",
    "depth_static_fraction",
    "depth_stereo_corr_px",
    "depth_scale_bias",
    "quantise",
)

MAD_TO_SIGMA = 1.4826  # 1 / Φ⁻¹(3/4): median |e| of N(0, σ²) is 0.6745 σ


# ---------------------------------------------------------------------------------------------
# Geometry (NumPy float64)
# ---------------------------------------------------------------------------------------------


def inside_t_np(xy: np.ndarray, bar_size, stem_size) -> np.ndarray:
    """xy: (N, 2) body-frame points, metres -> (N,) bool, inside the T outline (closed)."""
    xy = np.asarray(xy, float)
    bw, bh = bar_size
    sw, sh = stem_size
    x, y = xy[:, 0], xy[:, 1]
    in_bar = (np.abs(x) <= bw / 2) & (np.abs(y) <= bh / 2)
    in_stem = (np.abs(x) <= sw / 2) & (y <= -bh / 2) & (y >= -bh / 2 - sh)
    return in_bar | in_stem


def project_body(points_B: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray):
    """points_B: (N, 3) metres in B; (R (3, 3), t (3,)) = T_cam_B; K = [fx, fy, cx, cy]
    -> (uv (N, 2) pixels, z (N,) metres)."""
    pc = np.asarray(points_B, float) @ np.asarray(R, float).T + np.asarray(t, float)
    z = pc[:, 2]
    zs = np.where(z > 1e-9, z, 1.0)
    uv = project_points(pc, K[0], K[1], K[2], K[3], z=zs)
    return uv, z


def backproject_to_top_face(
    uv: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, thickness: float,
    bar_size, stem_size,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Body points seen at pixels uv on the top face (z_B = thickness) at pose T_cam_B = (R, t).

    Ray X = s K⁻¹[u, v, 1] meets the plane n·X = n·t + thickness, n = R[:, 2] (camera frame).
    Returns (P_B (N, 3) metres in B, on_face (N,) bool: the hit is in front of the camera and
    inside the T outline). uv: (N, 2) pixels; K = [fx, fy, cx, cy].
    """
    uv = np.asarray(uv, float).reshape(-1, 2)
    R, t = np.asarray(R, float), np.asarray(t, float)
    d = np.stack([(uv[:, 0] - K[2]) / K[0], (uv[:, 1] - K[3]) / K[1], np.ones(len(uv))], axis=1)
    n = R[:, 2]
    nd = d @ n
    ok = np.abs(nd) > 1e-12
    s = np.where(ok, (n @ t + thickness) / np.where(ok, nd, 1.0), -1.0)
    X = d * s[:, None]
    P_B = (X - t) @ R  # Rᵀ (X − t), row-wise
    on_face = ok & (s > 0) & inside_t_np(P_B[:, :2], bar_size, stem_size)
    return P_B, on_face


# ---------------------------------------------------------------------------------------------
# What one method reported over one sequence, and the statistics
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SequenceRecord:
    """Reports of one method for N keypoints over F scored frames of one sequence.

    Attributes:
        uv: (F, N, 2) float64 reported pixels (anything where not reported).
        uv_true: (F, N, 2) float64 true projections of the keypoints' body points.
        reported: (F, N) bool, the method reported the keypoint (with a depth reading).
        in_view: (F, N) bool, the body point is on the face and inside the image (only these
            point-frames are scored).
        depth_rel_error: (F, N) float64, z_read / z_true − 1 at the reported pixel (NaN where
            unknown).
        stride: control steps between consecutive scored frames.
        depth_true: (F, N) float64 z_true at the reported pixel, metres (None: not recorded).
        depth_rel_error_again: (F, N) the same frame's error under a second draw of the
            per-frame depth noise (the same camera: its static part shared), or None.
    """

    uv: np.ndarray
    uv_true: np.ndarray
    reported: np.ndarray
    in_view: np.ndarray
    depth_rel_error: np.ndarray
    stride: int = 1
    depth_true: np.ndarray | None = None
    depth_rel_error_again: np.ndarray | None = None

    def __post_init__(self) -> None:
        f, n = self.reported.shape
        for name, shape in (("uv", (f, n, 2)), ("uv_true", (f, n, 2)), ("in_view", (f, n)),
                            ("depth_rel_error", (f, n))):  # fmt: skip
            if getattr(self, name).shape != shape:
                raise ValueError(f"SequenceRecord.{name}: expected {shape}, got "
                                 f"{getattr(self, name).shape}")  # fmt: skip
        if self.stride < 1:
            raise ValueError(f"SequenceRecord.stride must be >= 1, got {self.stride}")


@dataclasses.dataclass(frozen=True)
class ProfileEstimate:
    """A measured tracker profile (TrackerProfile's fields) and the evidence behind it."""

    pixel_sigma_px: float
    depth_sigma_rel: float
    outlier_rate: float
    outlier_radius_px: float
    dropout_rate: float
    burst_start_rate: float
    burst_end_rate: float
    quantise: bool
    depth_corr_weight: float = 0.0
    depth_corr_px: float = 30.0
    depth_disparity_sigma_px: float = 0.0
    depth_baseline_m: float = 0.075
    depth_static_fraction: float = 0.7
    depth_stereo_corr_px: float = 6.0
    depth_scale_bias: float = 0.0
    stats: dict = dataclasses.field(default_factory=dict)

    def profile_fields(self) -> dict:
        """{field: value} for ``kpservo.sim.observe.TrackerProfile`` (plain Python values)."""
        out = {}
        for k in PROFILE_FIELDS:
            v = getattr(self, k)
            out[k] = bool(v) if k == "quantise" else float(v)
        return out


def _runs(missing: np.ndarray) -> list[tuple[int, bool]]:
    """Runs of True in a 1-D bool array -> [(length, censored_at_end)]."""
    out = []
    m = np.concatenate([[False], np.asarray(missing, bool), [False]])
    d = np.diff(m.astype(np.int8))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    n = len(missing)
    for s, e in zip(starts, ends, strict=True):
        out.append((int(e - s), bool(e == n)))
    return out


def burst_statistics(records: Sequence[SequenceRecord]) -> dict:
    """Missing-report runs over all records' in-view point sequences -> dropout / burst rates
    per scored frame (see the module docstring) and the counts behind them."""
    n_iso = n_long = n_long_ended = 0
    exposure = 0
    opportunities = 0  # (k, k+1) pairs with a report at k: chances for a burst to start
    n_scored = 0
    lengths = []
    for rec in records:
        missing = rec.in_view & ~rec.reported
        for i in range(missing.shape[1]):
            vis = rec.in_view[:, i]
            if not vis.any():
                continue
            # Only the in-view stretch counts (the T stays in view: this is all frames here).
            seq = missing[vis, i]
            n_scored += len(seq)
            # Frame 0 (the reference) is always reported: it is the opportunity for a run that
            # starts at the first scored frame.
            prev_reported = np.concatenate([[True], ~seq[:-1]])
            opportunities += int(np.sum(prev_reported))
            for length, censored in _runs(seq):
                if length >= 2:
                    n_long += 1
                    lengths.append(length)
                    if censored:
                        exposure += length - 2
                    else:
                        exposure += length - 1
                        n_long_ended += 1
                else:
                    n_iso += 1
    # Run-length estimates (exact when there are no i.i.d. dropouts; the HMM fit's start).
    e = n_long_ended / exposure if n_long and exposure else 1.0
    e_c = min(e, 0.95)
    s = n_long / max(opportunities, 1) / (1.0 - e_c) if n_long else 0.0
    chain_singles = n_long * e_c / (1.0 - e_c) if n_long else 0.0
    in_long = int(np.sum(lengths)) if lengths else 0
    dropout = max(n_iso - chain_singles, 0.0) / max(n_scored - in_long, 1)
    hmm = fit_missing_hmm(records, init=(min(max(s, 1e-4), 0.5), min(max(e, 1e-3), 0.99),
                                         min(max(dropout, 1e-4), 0.5)))  # fmt: skip
    return {
        "dropout_rate": hmm["dropout_rate"],
        "burst_start_rate": hmm["burst_start_rate"],
        "burst_end_rate": hmm["burst_end_rate"],
        "hmm_log_likelihood": hmm["log_likelihood"],
        "runs_dropout_rate": float(dropout),
        "runs_burst_start_rate": float(min(s, 1.0)),
        "runs_burst_end_rate": float(e),
        "num_opportunities": int(opportunities),
        "num_isolated_gaps": int(n_iso),
        "num_bursts": int(n_long),
        "num_bursts_ended": int(n_long_ended),
        "mean_burst_frames": float(np.mean(lengths)) if lengths else 0.0,
        "missing_fraction": float(
            sum(int(np.sum(r.in_view & ~r.reported)) for r in records) / max(n_scored, 1)
        ),
    }


def _hmm_log_likelihood(miss, view, weight, s: float, e: float, d: float) -> float:
    """log P(missing pattern | s, e, d) of the occlusion chain + i.i.d. dropout model.

    miss, view: (F, P) bool point sequences (missing report; in view), weight: (P,) how many
    points share each sequence. Hidden state per point visible / occluded, visible at frame 0
    (the reference); each frame the chain moves (visible -> occluded with s, occluded ->
    visible with e), then emits: occluded -> missing; visible -> missing with d. A point out
    of view emits nothing (likelihood 1)."""
    ll = np.zeros(miss.shape[1])
    a_v = np.ones(miss.shape[1])
    a_o = np.zeros(miss.shape[1])
    for k in range(miss.shape[0]):
        p_v = a_v * (1 - s) + a_o * e
        p_o = a_v * s + a_o * (1 - e)
        m, v = miss[k], view[k]
        em_v = np.where(v, np.where(m, d, 1 - d), 1.0)
        em_o = np.where(v, np.where(m, 1.0, 0.0), 1.0)
        a_v, a_o = p_v * em_v, p_o * em_o
        c = np.maximum(a_v + a_o, 1e-300)
        ll += np.log(c)
        a_v, a_o = a_v / c, a_o / c
    return float(ll @ weight)


def fit_missing_hmm(records: Sequence[SequenceRecord], init=(0.01, 0.2, 0.01)) -> dict:
    """Maximum-likelihood (s, e, d) per scored frame of the missing-report model (see
    ``_hmm_log_likelihood``), over every record's in-view points."""
    from scipy.optimize import minimize
    from scipy.special import expit

    # Every point's sequence, padded to the longest record (padding: out of view), and
    # identical sequences merged with a count (most points of a good tracker never miss).
    f_max = max(r.reported.shape[0] for r in records)
    cols = []
    for r in records:
        pad = f_max - r.reported.shape[0]
        miss = np.pad(r.in_view & ~r.reported, ((0, pad), (0, 0)))
        view = np.pad(r.in_view, ((0, pad), (0, 0)))
        cols.append(np.concatenate([miss, view]).T)  # (N, 2F)
    uniq, counts = np.unique(np.concatenate(cols), axis=0, return_counts=True)
    miss, view = uniq[:, :f_max].T, uniq[:, f_max:].T
    weight = counts.astype(float)
    if not np.any(miss):
        return {"burst_start_rate": 0.0, "burst_end_rate": 1.0, "dropout_rate": 0.0,
                "log_likelihood": 0.0}  # fmt: skip
    eps = 1e-6

    def unpack(x):
        return eps + (1 - 2 * eps) * expit(np.asarray(x))

    def nll(x):
        return -_hmm_log_likelihood(miss, view, weight, *unpack(x))

    x0 = np.log(np.asarray(init) / (1 - np.asarray(init)))
    res = minimize(nll, x0, method="Nelder-Mead",
                   options={"xatol": 1e-4, "fatol": 1e-3, "maxiter": 600})  # fmt: skip
    s, e, d = (float(v) for v in unpack(res.x))
    return {"burst_start_rate": s, "burst_end_rate": e, "dropout_rate": d,
            "log_likelihood": float(-res.fun)}  # fmt: skip


def estimate_profile(
    records: Sequence[SequenceRecord],
    *,
    outlier_px: float = 3.0,
    max_outlier_radius_px: float = 200.0,
    stereo: tuple[float, float, float] | None = None,
) -> ProfileEstimate:
    """Pool one method's records into a measured profile (see the module docstring).

    outlier_px: a report farther than this from the truth is an outlier, pixels.
    stereo: (focal_px, baseline_m, corr_px) of a stereo camera: the depth error is then fitted
        as the stereo terms (``depth_disparity_sigma_px``: 1.4826 · MAD of the disparity error
        f b / z_read − f b / z_true; ``depth_static_fraction``: its correlation with the same
        frame's error under a second per-frame draw; ``depth_scale_bias``: the median
        z_read / z_true − 1; the correlation length is the camera's) and ``depth_sigma_rel``
        is 0. Needs records with ``depth_true`` and ``depth_rel_error_again``.
    """
    if not records:
        raise ValueError("estimate_profile needs at least one SequenceRecord")
    strides = {r.stride for r in records}
    if len(strides) != 1:
        raise ValueError(f"records have different strides {sorted(strides)}")
    stride = strides.pop()
    err, rel, quant, z_true, rel2 = [], [], [], [], []
    for r in records:
        ok = r.reported & r.in_view
        e = (r.uv - r.uv_true)[ok]  # (M, 2)
        err.append(e)
        rel.append(r.depth_rel_error[ok])
        if stereo is not None:
            if r.depth_true is None or r.depth_rel_error_again is None:
                raise ValueError("stereo fitting needs records with depth_true and a second draw")
            z_true.append(r.depth_true[ok])
            rel2.append(r.depth_rel_error_again[ok])
        u = r.uv[ok]
        quant.append(np.abs(u - np.round(u)) < 1e-4)
    err = np.concatenate(err) if err else np.zeros((0, 2))
    rel = np.concatenate(rel) if rel else np.zeros(0)
    quant = np.concatenate(quant) if quant else np.zeros((0, 2), bool)
    n_rep = len(err)
    if n_rep == 0:
        raise ValueError("no reports of in-view points: nothing to measure")
    r_err = np.linalg.norm(err, axis=1)
    inl = r_err <= outlier_px
    n_in = int(inl.sum())
    if n_in == 0:
        raise ValueError(f"every report is an outlier (> {outlier_px} px): nothing to measure")
    e_in = err[inl]
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(e_in)))
    out_rate = 1.0 - n_in / n_rep
    r_min = min(max(3.0, 6.0 * sigma), max_outlier_radius_px)
    r_out = r_err[~inl]
    if len(r_out):
        mean_r2 = float(np.mean(np.minimum(r_out, max_outlier_radius_px) ** 2))
        r_max = min(math.sqrt(max(2.0 * mean_r2 - r_min**2, r_min**2)), max_outlier_radius_px)
    else:
        r_max = 40.0  # TrackerProfile's default; irrelevant at outlier_rate 0
    d_in = rel[inl]
    d_in = d_in[np.isfinite(d_in)]
    depth_sigma = (
        MAD_TO_SIGMA * float(np.median(np.abs(d_in - np.median(d_in)))) if len(d_in) else 0.0
    )
    stereo_fields = {}
    if stereo is not None:
        f_px, b_m, corr_px = stereo
        fb = f_px * b_m
        z = np.concatenate(z_true)[inl]
        r1, r2 = rel[inl], np.concatenate(rel2)[inl]
        use = np.isfinite(z) & np.isfinite(r1) & np.isfinite(r2) & (z > 0)
        d1 = fb / (z[use] * (1 + r1[use])) - fb / z[use]
        d2 = fb / (z[use] * (1 + r2[use])) - fb / z[use]
        if len(d1) < 10:
            raise ValueError("too few depth readings to fit the stereo terms")
        sd = MAD_TO_SIGMA * float(np.median(np.abs(d1 - np.median(d1))))
        keep = (np.abs(d1 - np.median(d1)) < 5 * sd) & (np.abs(d2 - np.median(d2)) < 5 * sd)
        share = float(np.clip(np.corrcoef(d1[keep], d2[keep])[0, 1], 0.0, 1.0))
        stereo_fields = dict(
            depth_disparity_sigma_px=sd, depth_baseline_m=b_m, depth_static_fraction=share,
            depth_stereo_corr_px=corr_px, depth_scale_bias=float(np.median(d_in)),
        )  # fmt: skip
        depth_sigma = 0.0
    b = burst_statistics(records)
    # Per scored frame -> per control step (first order): bursts last stride× longer in steps.
    s_step = b["burst_start_rate"] / stride
    e_step = b["burst_end_rate"] / stride
    n_frames = sum(r.reported.shape[0] for r in records)
    stats = {
        "num_sequences": len(records),
        "num_scored_frames": int(n_frames),
        "num_keypoints_per_sequence": [int(r.reported.shape[1]) for r in records],
        "num_point_frames_in_view": int(sum(int(r.in_view.sum()) for r in records)),
        "num_reports": int(n_rep),
        "num_inliers": n_in,
        "num_outliers": int(n_rep - n_in),
        "mean_reports_per_frame": float(n_rep / max(n_frames, 1)),
        "mean_inliers_per_frame": float(n_in / max(n_frames, 1)),
        "stride_steps": int(stride),
        "outlier_px": float(outlier_px),
        "pixel_bias_px": [float(x) for x in np.median(e_in, axis=0)],
        "pixel_rms_inliers_px": float(np.sqrt(np.mean(np.sum(e_in**2, axis=1)) / 2)),
        "pixel_p90_inliers_px": float(np.percentile(np.linalg.norm(e_in, axis=1), 90)),
        "outlier_error_median_px": float(np.median(r_out)) if len(r_out) else 0.0,
        "depth_bias_rel": float(np.median(d_in)) if len(d_in) else 0.0,
        "num_depth_samples": int(len(d_in)),
        "integer_pixel_fraction": float(np.mean(quant)) if quant.size else 0.0,
        "per_frame": b,
    }
    return ProfileEstimate(
        pixel_sigma_px=sigma,
        depth_sigma_rel=depth_sigma,
        outlier_rate=out_rate,
        outlier_radius_px=r_max,
        dropout_rate=b["dropout_rate"],
        burst_start_rate=min(s_step, 1.0),
        burst_end_rate=min(e_step, 1.0),
        quantise=bool(quant.size and np.mean(quant) > 0.9),
        stats=stats,
        **stereo_fields,
    )


@dataclasses.dataclass
class _ProbeState:
    probe: object
    P_B: np.ndarray
    on_face: np.ndarray
    rows: dict


def face_mask(world, R: np.ndarray, t: np.ndarray, erode_px: int = 0) -> np.ndarray:
    """(H, W) bool: the top face's silhouette at pose (R, t) (filled projected outline),
    eroded by ``erode_px``."""
    import cv2

    from kpservo.sim.tshape import top_face_corners

    intr = world.intrinsics
    K = np.array([intr.fx, intr.fy, intr.cx, intr.cy])
    uv, _ = project_body(top_face_corners(world.config), R, t, K)
    mask = np.zeros((intr.height, intr.width), np.uint8)
    cv2.fillPoly(mask, [np.round(uv).astype(np.int32).reshape(-1, 1, 2)], 1)
    if erode_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1, 2 * erode_px + 1))
        mask = cv2.erode(mask, k)
    return mask.astype(bool)


def record_profile_sequence(
    world,
    commands: np.ndarray,
    probes: Sequence,
    *,
    rng: np.random.Generator,
    q0: np.ndarray | None = None,
    edge_margin_px: int = 6,
    depth_kwargs: dict | None = None,
    on_frame: Callable[[int, int], None] | None = None,
) -> dict[str, SequenceRecord]:
    """Drive ``world`` (a ``TShapeWorld``) with ``commands`` (T, 3) from q0, render every frame
    once and feed every probe (trackers every frame, matchers every ``probe.stride``-th);
    -> {probe name: SequenceRecord}.

    Depth: the frame is rendered clean and the world's depth noise is added with ``rng``; the
    probe's reported pixels read depth from the noisy map with ``depth_kwargs`` (default: the
    pipeline's 5×5 median) and are compared with the clean map (bilinear) at the same pixel.
    Seeds and I_0 features lie in the top face's silhouette eroded by ``edge_margin_px`` (as
    the pipeline keeps keypoints off the outline).
    """
    from kpservo.sim.render import apply_depth_noise, static_depth_field
    from kpservo.vision.camera import sample_depth

    depth_kwargs = {"method": "median", "window": 5} if depth_kwargs is None else depth_kwargs
    commands = np.asarray(commands, float)
    world.reset(qpos=np.zeros(3) if q0 is None else q0)
    intr = world.intrinsics
    K = np.array([intr.fx, intr.fy, intr.cx, intr.cy])
    cfg = world.config
    noise = cfg.depth_noise()
    static = static_depth_field(noise, (cfg.height, cfg.width), int(cfg.seed))

    def render():
        frame = world.capture(noisy=False)
        return frame.rgb, frame.depth, apply_depth_noise(frame.depth, noise, rng, static)

    T0 = world.body_pose_cam()
    R0, t0 = np.asarray(T0.R, float), np.asarray(T0.t, float)
    rgb0, _, _ = render()
    mask0 = face_mask(world, R0, t0, edge_margin_px)
    states = []
    for p in probes:
        uv0 = p.start(rgb0, mask0)
        P_B, on = backproject_to_top_face(uv0, R0, t0, K, cfg.thickness_m, cfg.bar_size_m,
                                          cfg.stem_size_m)  # fmt: skip
        keys = ("uv", "uv_true", "reported", "in_view", "depth_rel_error", "depth_true")
        rows = {k: [] for k in keys + (("depth_rel_error_again",) if static is not None else ())}
        states.append(_ProbeState(p, P_B, on, rows))
    n_steps = len(commands)
    for k, u in enumerate(commands, start=1):
        world.apply(u)
        due = [s for s in states if k % s.probe.stride == 0]
        if not due:
            continue
        rgb, depth_clean, depth_noisy = render()
        # a second draw of the per-frame noise on the same frame (the stereo model's static
        # part is shared): measures the static share as the pipeline's depth sampling sees it
        again = None if static is None else apply_depth_noise(depth_clean, noise, rng, static)
        T = world.body_pose_cam()
        R, t = np.asarray(T.R, float), np.asarray(T.t, float)
        for s in due:
            uv, rep = s.probe.observe(rgb)
            uv_true, z = project_body(s.P_B, R, t, K)
            in_img = (
                (uv_true[:, 0] >= -0.5) & (uv_true[:, 0] <= intr.width - 0.5)
                & (uv_true[:, 1] >= -0.5) & (uv_true[:, 1] <= intr.height - 0.5)
            )  # fmt: skip
            in_view = s.on_face & in_img & (z > 0)
            zr, okr = sample_depth(depth_noisy, uv, **depth_kwargs)
            zc, okc = sample_depth(depth_clean, uv, method="bilinear")
            rel = np.where(okr & okc, zr / np.where(okc, zc, 1.0) - 1.0, np.nan)
            s.rows["uv"].append(uv)
            s.rows["uv_true"].append(uv_true)
            s.rows["reported"].append(rep & okr)  # the model's "valid": reported with depth
            s.rows["in_view"].append(in_view)
            s.rows["depth_rel_error"].append(rel)
            s.rows["depth_true"].append(np.where(okc, zc, np.nan))
            if again is not None:
                za, oka = sample_depth(again, uv, **depth_kwargs)
                s.rows["depth_rel_error_again"].append(
                    np.where(oka & okc, za / np.where(okc, zc, 1.0) - 1.0, np.nan)
                )
        if on_frame is not None:
            on_frame(k, n_steps)
    out = {}
    for s in states:
        if not s.rows["uv"]:
            continue
        arr = {k: np.stack(v) for k, v in s.rows.items()}
        out[s.probe.name] = SequenceRecord(stride=s.probe.stride, **arr)
    return out


def profile_yaml(name: str, est: ProfileEstimate, header: Sequence[str]) -> str:
    """The text of conf/profile/<name>.yaml: a comment header, then TrackerProfile's fields."""
    lines = [f"# {h}" if h else "#" for h in header]
    lines.append("# Fields: kpservo.sim.observe.TrackerProfile (loaded by kpservo.batch.ablation).")
    for k, v in est.profile_fields().items():
        if isinstance(v, bool):
            lines.append(f"{k}: {'true' if v else 'false'}")
        else:
            lines.append(f"{k}: {v:.6g}")
    return "\n".join(lines) + "\n"
