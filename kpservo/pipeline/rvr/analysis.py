"""Per-method analysis of one recorded sequence (paper Tables I–II, Figs. 6–7)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import cv2
import numpy as np

from kpservo.geometry import so3
from kpservo.geometry.se3 import Pose
from kpservo.pipeline.estimate import PoseEstimator, PoseEstimatorConfig
from kpservo.pipeline.identification import DepthSamplingConfig
from kpservo.pipeline.rvr.excitation import KINDS, infer_kind
from kpservo.pipeline.rvr.tracking import Reidentifier
from kpservo.rgbd import RGBDFrame
from kpservo.vision.camera import frame_points
from kpservo.vision.trackers import make_tracker

METHODS = ("xfeat+rotref", "lk", "sift")


@dataclasses.dataclass(frozen=True)
class AnalysisConfig:
    """Per-sequence analysis settings.

    Attributes:
        depth, estimator: depth sampling and RANSAC-KU (the same for every method).
        min_displacement_px: moving-keypoint test (paper: 10 px).
        max_seeds: LK seeds over the whole first image.
        tracker: temporal tracker of the "lk" method.
        num_refs: rotated references of the "+rotref" methods (paper: 12).
        xfeat_top_k: XFeat keypoints per image (inside the motion mask).
        mask_dilate_px: the per-frame motion masks are dilated by this (the matchers look only
            there; static camera, so the mask is found without any annotation).
        ratio_threshold: rank-1 verdict σ1/σ2 > this (paper: 10).
        seed: RANSAC key base.
    """

    # (grouped by the stage that reads them: keypoints, then matching, then pose and PCA)
    min_displacement_px: float = 10.0
    max_seeds: int = 1000
    tracker: str = "lk"
    depth: DepthSamplingConfig = dataclasses.field(default_factory=DepthSamplingConfig)
    num_refs: int = 12
    xfeat_top_k: int = 1024
    mask_dilate_px: int = 8
    estimator: PoseEstimatorConfig = dataclasses.field(default_factory=PoseEstimatorConfig)
    ratio_threshold: float = 10.0
    seed: int = 0


@dataclasses.dataclass
class MethodAnalysis:
    """One method on one sequence.

    Attributes:
        method, kind ("translation"/"rotation", commanded).
        R: (T+1, 3, 3), t: (T+1, 3) relative poses (KU, p_k = R p_0 + t), ok: (T+1,).
        num_inliers: (T+1,), residual_px: (T+1,) mean inlier reprojection residual.
        translation: (T+1, 3) displacement of the keypoint centroid, metres (see
            ``analyse_sequence``). rotvec: (T+1, 3) axis-angle, radians (θ ≤ π).
        cumulative_angle_deg: (T+1,) unwrapped signed rotation about the principal axis
            (positive = counter-clockwise seen from the camera).
        sv_t, sv_r: (3,) singular values of the 3×T translation / axis-angle matrices.
        quality: n̄_in / (1 + r̄_in). mean_inliers: n̄_in. active_dof: "translation"/"rotation".
        sigma_ratio: σ1/σ2 on the active DoF. rank1: sigma_ratio > threshold.
        uv: (T+1, N, 2), visible: (T+1, N) keypoint identities of I_0 per frame;
            kp_residual_px: (N,) mean residual per keypoint (nan if never an inlier).
        seconds: wall time of the method on this sequence.
    """

    method: str
    kind: str
    R: np.ndarray
    t: np.ndarray
    ok: np.ndarray
    num_inliers: np.ndarray
    residual_px: np.ndarray
    translation: np.ndarray
    rotvec: np.ndarray
    cumulative_angle_deg: np.ndarray
    sv_t: np.ndarray
    sv_r: np.ndarray
    quality: float
    mean_inliers: float
    active_dof: str
    sigma_ratio: float
    rank1: bool
    uv: np.ndarray
    visible: np.ndarray
    kp_residual_px: np.ndarray
    seconds: float

    @property
    def ratio_t(self) -> float:
        return float(self.sv_t[0] / max(self.sv_t[1], 1e-30))

    @property
    def ratio_r(self) -> float:
        return float(self.sv_r[0] / max(self.sv_r[1], 1e-30))

    def best_keypoints(self, n: int = 6) -> np.ndarray:
        """Indices of the ``n`` keypoints with the lowest mean residual among those seen in
        every frame (fewer frames are allowed, in steps, when too few are seen throughout)."""
        seen = self.visible.mean(axis=0)
        res = np.where(np.isfinite(self.kp_residual_px), self.kp_residual_px, np.inf)
        for frac in (1.0, 0.9, 0.75, 0.5, 0.0):
            cand = np.flatnonzero((seen >= frac - 1e-9) & np.isfinite(res))
            if cand.size >= n or frac == 0.0:
                return cand[np.argsort(res[cand], kind="stable")[:n]]
        return np.zeros(0, np.int64)  # pragma: no cover

    def summary(self) -> dict:
        return {
            "method": self.method,
            "kind": self.kind,
            "active_dof": self.active_dof,
            "sigma_ratio": self.sigma_ratio,
            "rank1": self.rank1,
            "sigma_ratio_t": self.ratio_t,
            "sigma_ratio_r": self.ratio_r,
            "singular_values_t_m": [float(x) for x in self.sv_t],
            "singular_values_r_rad": [float(x) for x in self.sv_r],
            "tracking_quality": self.quality,
            "mean_inliers": self.mean_inliers,
            "mean_residual_px": float(np.nanmean(self.residual_px[1:]))
            if np.any(np.isfinite(self.residual_px[1:])) else float("nan"),
            "pose_ok_fraction": float(np.mean(self.ok[1:])),
            "final_translation_m": float(np.linalg.norm(self.translation[-1])),
            "total_rotation_deg": float(self.cumulative_angle_deg[-1]),
            "seconds": self.seconds,
        }  # fmt: skip


def _dilated_masks(images: np.ndarray, px: int) -> np.ndarray:
    from kpservo.vision.motion import motion_masks

    masks = motion_masks(images)
    if px <= 0:
        return masks
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return np.stack([cv2.dilate(m.astype(np.uint8), k).astype(bool) for m in masks])


def correspondences(
    frames: Sequence[RGBDFrame], method: str, cfg: AnalysisConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints of I_0 followed through the sequence -> (uv (T+1, N, 2), visible (T+1, N)).

    "lk" (and any tracker name) seeds over the whole I_0 and tracks; a matcher method
    (see Reidentifier) matches every frame to I_0 inside the motion masks. Either way the
    keypoints that move less than ``min_displacement_px`` over the sequence are dropped as
    background (paper Sec. III-B).
    """
    images = np.asarray([f.rgb for f in frames])
    T1 = len(frames)
    if method in ("lk", "lk_anchored"):
        from kpservo.vision.motion import discover_moving_keypoints

        mk = discover_moving_keypoints(images, tracker=make_tracker(method),
                                       max_seeds=cfg.max_seeds,
                                       min_displacement_px=cfg.min_displacement_px,
                                       min_visible_fraction=0.0)  # fmt: skip
        return mk.tracks.astype(np.float32), mk.visible
    masks = _dilated_masks(images, cfg.mask_dilate_px)
    kw = {"top_k": cfg.xfeat_top_k} if method.startswith("xfeat") else {}
    reid = Reidentifier(method, images[0], masks[0], num_refs=cfg.num_refs, matcher_kwargs=kw)
    kp0 = reid.ref_features.kpts
    N = kp0.shape[0]
    uv = np.repeat(kp0[None].astype(np.float32), T1, axis=0)
    vis = np.zeros((T1, N), bool)
    vis[0] = True
    for k in range(1, T1):
        idx0, _, kpts1 = reid.match(images[k], masks[k])
        uv[k, idx0] = kpts1
        vis[k, idx0] = True
    disp = np.where(vis, np.linalg.norm(uv - uv[:1], axis=2), 0.0).max(axis=0)
    keep = disp >= cfg.min_displacement_px
    return uv[:, keep], vis[:, keep]


def analyse_sequence(
    frames: Sequence[RGBDFrame],
    method: str,
    cfg: AnalysisConfig | None = None,
    *,
    kind: str | None = None,
    commands: np.ndarray | None = None,
) -> MethodAnalysis:
    """One method on one sequence: correspondences → RANSAC-KU per frame against I_0 →
    quality, PCA of translations and axis-angles, active DoF, rank-1 verdict.

    Translations are those of the keypoint centroid c of I_0 (t_c = R c + t − c) rather than
    KU's t, which is the motion of the camera-frame origin: a body turning in place away from
    the optical axis sweeps t around a circle of twice its distance to the axis, which is not
    motion of the body. The PCA is the paper's: SVD of the 3×T matrix (frames 1..T, not
    centred, I_0 = I_1). Axis-angles come from a float64 log (θ ≤ π): past 180° the vector flips
    sign but stays on the axis, so a multi-turn sequence is still rank 1.
    ``active_dof`` compares the RMS translation with the RMS rotation times the keypoints' RMS
    radius (both metres of body-point motion).
    """
    from kpservo.vision.quality import frame_quality, tracking_quality

    cfg = cfg or AnalysisConfig()
    if kind is None:
        kind = infer_kind(commands) if commands is not None else "translation"
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if len(frames) < 3:
        raise ValueError(f"a sequence needs at least 3 frames, got {len(frames)}")
    t_start = time.perf_counter()
    uv, vis = correspondences(frames, method, cfg)
    T1, N = vis.shape
    if N < 3:
        raise ValueError(f"{method}: only {N} moving keypoints found (need >= 3)")
    intr = frames[0].intrinsics
    P = np.zeros((T1, N, 3), np.float32)
    valid = np.zeros((T1, N), bool)
    for k, f in enumerate(frames):
        P[k], valid[k] = frame_points(f, uv[k], **cfg.depth.kwargs())
    valid &= vis & valid[0][None]
    est = PoseEstimator(cfg.estimator, intr, seed=cfg.seed)
    ests = est.batch(P[0], P, valid)
    R = np.stack([e.R for e in ests])
    t = np.stack([e.t for e in ests])
    ok = np.array([e.ok for e in ests])
    n_in = np.zeros(T1)
    r_in = np.full(T1, np.nan)
    kp_res_sum = np.zeros(N)
    kp_res_n = np.zeros(N)
    from kpservo.vision.quality import reprojection_residual_px

    for k, e in enumerate(ests):
        q = frame_quality(Pose(e.R, e.t), e.inliers, P[0], uv[k], intr)
        n_in[k], r_in[k] = q.num_inliers, q.residual_px
        if k and e.inliers.any():
            r = reprojection_residual_px(Pose(e.R, e.t), P[0][e.inliers], uv[k][e.inliers],
                                         intr)  # fmt: skip
            kp_res_sum[e.inliers] += r
            kp_res_n[e.inliers] += 1
    kp_res = np.where(kp_res_n > 0, kp_res_sum / np.maximum(kp_res_n, 1), np.nan)
    inl0 = valid[0] & np.any(np.stack([e.inliers for e in ests[1:]]), axis=0)
    c = P[0][inl0].astype(np.float64).mean(axis=0) if inl0.any() else np.zeros(3)
    trans = np.einsum("kij,j->ki", R, c) + t - c
    rotvec = so3.log_np(R)
    use = ok.copy()
    use[0] = False  # frame 0 is I_0 itself (identity, zero): adds nothing to the PCA
    if use.sum() < 2:
        raise ValueError(f"{method}: pose estimation failed in {int((~ok[1:]).sum())} of "
                         f"{T1 - 1} frames")  # fmt: skip
    sv_t = np.linalg.svd(trans[use], compute_uv=False)
    _, sv_r, Vr = np.linalg.svd(rotvec[use], full_matrices=False)
    axis = Vr[0] * (1.0 if Vr[0][2] <= 0 else -1.0)  # towards the camera: CCW seen from it > 0
    cum = np.zeros(T1)
    prev = np.eye(3)
    for k in range(1, T1):
        if ok[k]:
            inc = so3.log_np(R[k] @ prev.T)
            cum[k] = cum[k - 1] + float(axis @ inc)
            prev = R[k]
        else:
            cum[k] = cum[k - 1]
    pts = P[0][inl0].astype(np.float64)
    radius = float(np.sqrt(np.mean(np.sum((pts - c) ** 2, axis=1)))) if len(pts) else 0.0
    n_use = int(use.sum())
    amp_t = sv_t[0] / math.sqrt(n_use)
    amp_r = sv_r[0] / math.sqrt(n_use) * radius
    active = "translation" if amp_t >= amp_r else "rotation"
    sv = sv_t if active == "translation" else sv_r
    ratio = float(sv[0] / max(sv[1], 1e-30))
    quality = tracking_quality(n_in[1:], r_in[1:])
    return MethodAnalysis(
        method=method, kind=kind, R=R, t=t, ok=ok, num_inliers=n_in, residual_px=r_in,
        translation=trans, rotvec=rotvec, cumulative_angle_deg=np.degrees(cum),
        sv_t=sv_t, sv_r=sv_r, quality=quality, mean_inliers=float(n_in[1:].mean()),
        active_dof=active, sigma_ratio=ratio, rank1=ratio > cfg.ratio_threshold,
        uv=uv, visible=vis, kp_residual_px=kp_res, seconds=time.perf_counter() - t_start,
    )  # fmt: skip
