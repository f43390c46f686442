"""Relative pose of every frame of a real RGB-D folder w.r.t. its first frame.

    python experiments/relative_pose.py data_dir=../shared/data/redkitchen-300-349 [key=value ...]

Per frame k: match frame s = 0 ↔ frame k (per-frame matcher), sample depth at both keypoint
sets, estimate the pose, compare with the folder's poses (camera-to-world; the pose of k
relative to s is ``inv(pose_k) @ pose_s``).

Two estimators run side by side on the same frames:

- ``baseline``: SIFT + Lowe ratio 0.85 + nearest-pixel depth + 3-point RANSAC-Kabsch, colour
  and depth taken as registered (what a plain pipeline does; fixed, not configurable);
- ours (config below, defaults picked by measurement on all three redkitchen windows, see
  docs/architecture.md): depth registered to colour by a similarity fitted to the sequence's
  own edges where that fit clearly beats the identity (no ground truth), matcher + bilinear
  depth with straddle rejection, then ``estimator=reprojection``:
  ``kpservo.geometry.reprojection.estimate_pose_reprojection`` with the 3D points of frame s,
  the keypoints of frame k and frame k's depth at them as the prior (RANSAC-KU for inliers
  and a start, Levenberg–Marquardt on the reprojection error started from the KU pose and
  the previous frame's pose, inliers re-chosen in the image). Direct to frame 0, falling back
  to chaining through the previous frame when frame 0 has too few inliers.
  ``estimator=ku depth.method=bilinear`` is the previous default (RANSAC-KU + ray GN).

Writes into the Hydra run dir: ``metrics.json`` (``rotation_error_deg`` and
``translation_error_m``, each ``{median, p90}`` over frames 1..T-1, for ours; the same for
``baseline``; their ratios ``ratio_to_baseline``; the registration's fit and gate; for each,
``lever_arm``: the translation error explained as a rotation about a point b, see ``lever_arm``),
``per_frame.csv`` and ``errors.png``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import time
from pathlib import Path

import hydra
import jax
import jax.numpy as jnp
import numpy as np
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, OmegaConf

from kpservo.geometry import Pose, ransac_kabsch, so3
from kpservo.geometry.ransac import DEFAULT_THRESHOLD_M
from kpservo.geometry.reprojection import ReprojectionNoise, estimate_pose_reprojection
from kpservo.vision.camera import (
    DepthRegistration,
    Intrinsics,
    back_project,
    estimate_depth_registration,
    sample_depth,
)
from kpservo.vision.io import read_rgbd_folder
from kpservo.vision.matchers import make_matcher

log = logging.getLogger("relative_pose")


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class MatcherConf:
    name: str = "xfeat"  # sift | orb | xfeat | xfeat+lighterglue
    ratio: float = 0.85  # Lowe's ratio (sift, orb); paper: 0.85
    mutual: bool = False  # sift: also require mutual nearest neighbours
    max_features: int = 0  # sift/orb feature cap (0 = all for SIFT)
    top_k: int = 2048  # xfeat keypoints per image


@dataclasses.dataclass
class DepthConf:
    method: str = "nearest"  # nearest | bilinear | median (on the registered depth)
    window: int = 5  # median window, pixels (odd)
    edge_threshold: float | None = 0.03  # straddle rejection, relative depth spread; null = off
    min_depth: float = 0.3  # metres; readings outside [min, max] are invalid
    max_depth: float = 4.0


@dataclasses.dataclass
class RegistrationConf:
    mode: str = "auto"  # auto (fit to this sequence's edges) | none | manual
    scale: float = 1.0  # manual: f_colour / f_depth
    du: float = 0.0  # manual: pixels
    dv: float = 0.0
    bx: float = 0.0  # manual: the colour camera's centre in the depth camera's frame, metres
    by: float = 0.0
    baseline: bool = False  # auto: also fit (bx, by), the parallax a similarity leaves out
    num_frames: int = 5  # auto: frames (evenly spread over the window) used for the fit
    min_gain_px: float = 0.5  # auto: keep the fit only if it lowers the edge cost by this (px)
    min_gain_rel: float = 0.1  # auto: ... and by this fraction of the identity's cost


@dataclasses.dataclass
class RansacConf:
    num_hypotheses: int = 512  # 3-point samples per frame
    threshold_m: float = DEFAULT_THRESHOLD_M  # inlier distance, metres (geometry.ransac)
    lo_iterations: int = 2  # local-optimisation refits
    min_inliers: int = 6  # below: the frame has no pose
    seed: int = 0  # JAX PRNG seed (frame k uses fold_in(seed, k))


@dataclasses.dataclass
class RefineConf:
    enabled: bool = True  # ray-aware Gauss–Newton on the RANSAC inliers
    sigma_px: float = 1.0  # keypoint noise across the ray, pixels
    depth_k: float = 0.003  # depth noise along the ray: sigma_z = depth_k * z^2 (Kinect-like)
    iterations: int = 5
    huber: float = 2.0  # Huber threshold on the Mahalanobis residual


@dataclasses.dataclass
class ReprojectionConf:
    # kpservo.geometry.reprojection.estimate_pose_reprojection: reference 3D points of frame s,
    # keypoints of frame k, frame k's depth at them as a weak prior.
    sigma_px: float = 0.5  # keypoint noise, pixels
    prior_sigma_rel: float = 0.0015  # σ/z of frame k's depth as a prior (strong: see docs)
    cauchy_px: float = 2.0  # scale of the Cauchy kernel on the pixel residual, pixels
    inlier_px: float = 3.0  # reprojection residual below which a match is an inlier, pixels
    iterations: int = 8  # Levenberg–Marquardt steps of each fit
    use_prev: bool = True  # start also from the previous frame's pose (direct pairs)


@dataclasses.dataclass
class RelativePoseConf:
    data_dir: str = MISSING  # folder in the 7-Scenes / tsdf-fusion layout
    depth_scale: float = 1e-3  # metres per raw depth unit (7-Scenes: millimetres)
    first: int | None = None  # first frame number to use (inclusive; null = from the start)
    last: int | None = None  # last frame number (inclusive; null = to the end)
    stride: int = 1  # use every stride-th frame
    mode: str = "auto"  # direct (to frame 0) | chain (to the previous frame) | auto
    chain_min_inliers: int = 30  # auto: fewer direct inliers than this -> chain instead
    estimator: str = "reprojection"  # reprojection (2D-3D fit) | ku (RANSAC-KU + refine below)
    matcher: MatcherConf = dataclasses.field(default_factory=MatcherConf)
    depth: DepthConf = dataclasses.field(default_factory=DepthConf)
    registration: RegistrationConf = dataclasses.field(default_factory=RegistrationConf)
    ransac: RansacConf = dataclasses.field(default_factory=RansacConf)
    refine: RefineConf = dataclasses.field(default_factory=RefineConf)
    reprojection: ReprojectionConf = dataclasses.field(default_factory=ReprojectionConf)
    baseline: bool = True  # also run the plain SIFT baseline on the same frames
    plot: bool = True  # write errors.png


ConfigStore.instance().store(name="relative_pose_schema", node=RelativePoseConf)


# ---------------------------------------------------------------------------------------------
# Estimation
# ---------------------------------------------------------------------------------------------

_PAD = 256  # matches are padded to a multiple of this so RANSAC compiles for few shapes


@jax.jit(static_argnames=("num_hypotheses", "lo_iterations", "min_inliers"))
def _ransac(key, P, Q, valid, threshold, *, num_hypotheses, lo_iterations, min_inliers):
    return ransac_kabsch(
        key,
        P,
        Q,
        valid,
        num_hypotheses=num_hypotheses,
        threshold=threshold,
        lo_iterations=lo_iterations,
        min_inliers=min_inliers,
    )


def fit_pose(key, P: np.ndarray, Q: np.ndarray, valid: np.ndarray, rc: RansacConf):
    """RANSAC-Kabsch on padded arrays -> (T (4, 4) float64 mapping P to Q, inliers (N,), ok)."""
    n = P.shape[0]
    m = max(_PAD, -(-n // _PAD) * _PAD)
    Pp = np.zeros((m, 3), np.float32)
    Qp = np.zeros((m, 3), np.float32)
    vp = np.zeros(m, bool)
    Pp[:n], Qp[:n], vp[:n] = P, Q, valid
    res = _ransac(
        key,
        jnp.asarray(Pp),
        jnp.asarray(Qp),
        jnp.asarray(vp),
        rc.threshold_m,
        num_hypotheses=rc.num_hypotheses,
        lo_iterations=rc.lo_iterations,
        min_inliers=rc.min_inliers,
    )
    T = np.eye(4)
    T[:3, :3] = np.asarray(res.pose.R, np.float64)
    T[:3, 3] = np.asarray(res.pose.t, np.float64)
    return T, np.asarray(res.inliers)[:n], bool(res.ok)


@jax.jit(static_argnames=("num_hypotheses", "lo_iterations", "min_inliers", "iterations"))
def _reprojection(
    key, P, uv, z, valid, intr, prev_R, prev_t, prev_ok, noise, threshold, inlier_px, **static
):
    return estimate_pose_reprojection(
        key, P, uv, z, valid, intr, Pose(prev_R, prev_t), prev_ok, noise=noise,
        threshold=threshold, inlier_px=inlier_px, **static,
    )  # fmt: skip


def fit_pose_reprojection(
    key,
    P_ref: np.ndarray,
    uv: np.ndarray,
    z: np.ndarray,
    valid: np.ndarray,
    intr: Intrinsics,
    prev: np.ndarray | None,
    rc: RansacConf,
    pc: ReprojectionConf,
):
    """estimate_pose_reprojection on padded arrays.

    P_ref: (N, 3) metres, 3D points of frame s; uv: (N, 2) pixels, their keypoints in frame k;
    z: (N,) metres, frame k's depth at uv (0 = none: the match still counts in the pixel fit);
    valid: (N,) bool (P_ref has depth); prev: (4, 4) an extra start, or None.
    Returns (T (4, 4) float64 mapping frame-s points into frame k, inliers (N,), ok)."""
    n = P_ref.shape[0]
    m = max(_PAD, -(-n // _PAD) * _PAD)
    Pp = np.zeros((m, 3), np.float32)
    uvp = np.zeros((m, 2), np.float32)
    zp = np.zeros(m, np.float32)
    vp = np.zeros(m, bool)
    Pp[:n], uvp[:n], zp[:n], vp[:n] = P_ref, uv, z, valid
    T0 = np.eye(4) if prev is None else prev
    res = _reprojection(
        key, jnp.asarray(Pp), jnp.asarray(uvp), jnp.asarray(zp), jnp.asarray(vp),
        jnp.asarray([intr.fx, intr.fy, intr.cx, intr.cy], jnp.float32),
        jnp.asarray(T0[:3, :3], jnp.float32), jnp.asarray(T0[:3, 3], jnp.float32),
        jnp.asarray(prev is not None),
        ReprojectionNoise.default(pc.sigma_px, pc.prior_sigma_rel, pc.cauchy_px),
        jnp.float32(rc.threshold_m), jnp.float32(pc.inlier_px),
        num_hypotheses=rc.num_hypotheses, lo_iterations=rc.lo_iterations,
        min_inliers=rc.min_inliers, iterations=pc.iterations,
    )  # fmt: skip
    T = np.eye(4)
    T[:3, :3] = np.asarray(res.pose.R, np.float64)
    T[:3, 3] = np.asarray(res.pose.t, np.float64)
    return T, np.asarray(res.inliers)[:n], bool(res.ok)


def _hat(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack(
        [
            np.stack([z, -v[:, 2], v[:, 1]], 1),
            np.stack([v[:, 2], z, -v[:, 0]], 1),
            np.stack([-v[:, 1], v[:, 0], z], 1),
        ],
        axis=1,
    )


def point_covariance(X: np.ndarray, fx: float, sigma_px: float, depth_k: float) -> np.ndarray:
    """(N, 3) back-projected points -> (N, 3, 3) covariances: σ_l = z σ_px / f across the ray,
    σ_r = √(σ_l² + (k z²)²) along it (depth noise grows as z², Khoshelham & Elberink 2012)."""
    z = X[:, 2]
    ray = X / np.linalg.norm(X, axis=1, keepdims=True)
    var_l = (z * sigma_px / fx) ** 2
    var_r = var_l + (depth_k * z * z) ** 2
    return var_l[:, None, None] * np.eye(3) + (var_r - var_l)[:, None, None] * (
        ray[:, :, None] * ray[:, None, :]
    )


def refine_pose_ray(
    T: np.ndarray, P: np.ndarray, Q: np.ndarray, fx: float, rc: RefineConf
) -> np.ndarray:
    """Ray-aware refinement of T (P -> Q): Gauss–Newton on Σ_i ρ(r_iᵀ S_i⁻¹ r_i) with
    r_i = q_i − (R p_i + t), S_i = C(q_i) + R C(p_i) Rᵀ and ρ Huber. Depth noise is far larger
    along the ray than across it; plain Kabsch weighs both alike and lets the far, noisy
    points pull the pose (scripts/bench_geometry.py, section "refine": 0.41° -> 0.07° median
    about the plane normal).
    P, Q: (N, 3) float64 metres (inliers); returns (4, 4)."""
    if len(P) < 3:
        return T
    from scipy.spatial.transform import Rotation

    R, t = T[:3, :3].copy(), T[:3, 3].copy()
    CP = point_covariance(P, fx, rc.sigma_px, rc.depth_k)
    CQ = point_covariance(Q, fx, rc.sigma_px, rc.depth_k)
    for _ in range(rc.iterations):
        W = np.linalg.inv(CQ + R @ CP @ R.T)
        RP = P @ R.T
        r = Q - (RP + t)
        J = np.concatenate([-_hat(RP), np.broadcast_to(np.eye(3), (len(P), 3, 3))], axis=2)
        m = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", r, W, r), 1e-300))
        h = np.where(m < rc.huber, 1.0, rc.huber / m)
        JW = np.einsum("n,nki,nkl->nil", h, J, W)
        dx = np.linalg.solve(np.einsum("nil,nlj->ij", JW, J), np.einsum("nil,nl->i", JW, r))
        R = Rotation.from_rotvec(dx[:3]).as_matrix() @ R  # left perturbation: R p -> exp(δ) R p
        t = t + dx[3:]
        if np.linalg.norm(dx) < 1e-10:
            break
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out if np.all(np.isfinite(out)) else T


@dataclasses.dataclass
class Estimator:
    """One configured estimator: matcher + depth sampling + RANSAC (+ registration)."""

    matcher: object
    depth_kwargs: dict
    ransac: RansacConf
    intrinsics: Intrinsics  # of the colour image, after registration
    registration: DepthRegistration
    depth_intrinsics: Intrinsics  # of the raw depth maps
    mode: str = "direct"
    chain_min_inliers: int = 30
    refine: RefineConf | None = None
    reprojection: ReprojectionConf | None = None  # set: the 2D-3D fit instead of KU + refine

    def prepare(self, frame):
        depth = self.registration.warp_depth(frame.depth, self.depth_intrinsics)
        return self.matcher.detect(frame.rgb), depth

    def pair(self, key, a, b, prev=None):
        """(features, depth) of frames a and b -> (T_b_a (4, 4), num_inliers, num_matches, ok);
        prev: (4, 4) a guess of T_b_a (the reprojection fit's second start) or None."""
        fa, da = a
        fb, db = b
        m = self.matcher.match_features(fa, fb)
        if len(m) < 3:
            return np.eye(4), 0, len(m), False
        za, va = sample_depth(da, m.kpts0, **self.depth_kwargs)
        zb, vb = sample_depth(db, m.kpts1, **self.depth_kwargs)
        Pa, _ = back_project(m.kpts0, za, self.intrinsics)
        if self.reprojection is not None:
            pc = self.reprojection
            T, inl, ok = fit_pose_reprojection(
                key, Pa, m.kpts1, np.where(vb, zb, 0.0), va, self.intrinsics,
                prev if pc.use_prev else None, self.ransac, pc,
            )  # fmt: skip
            return T, int(inl.sum()), len(m), ok
        Pb, _ = back_project(m.kpts1, zb, self.intrinsics)
        T, inl, ok = fit_pose(key, Pa, Pb, va & vb, self.ransac)
        if ok and self.refine is not None and self.refine.enabled:
            T = refine_pose_ray(
                T,
                Pa[inl].astype(np.float64),
                Pb[inl].astype(np.float64),
                self.intrinsics.fx,
                self.refine,
            )
        return T, int(inl.sum()), len(m), ok

    def run(self, frames) -> list[dict]:
        """Poses of frames[k] relative to frames[0] -> per-frame dicts (k = 0 included); the
        motion of the depth camera where the registration has a baseline
        (``colour_to_depth_motion``), else of the colour camera (the same camera then)."""
        base_key = jax.random.key(self.ransac.seed)
        prep = [self.prepare(f) for f in frames]
        out = [dict(T=np.eye(4), num_inliers=-1, num_matches=-1, ok=True, chained=False)]
        for k in range(1, len(frames)):
            key = jax.random.fold_in(base_key, k)
            chained = False
            if self.mode == "chain" and k > 1:
                T, n_in, n_m, ok = self.pair(key, prep[k - 1], prep[k])
                T, chained = T @ out[k - 1]["T"], True
            else:
                last = out[k - 1]
                prev = last["T"] if k > 1 and last["ok"] else None
                T, n_in, n_m, ok = self.pair(key, prep[0], prep[k], prev)
                if self.mode == "auto" and k > 1 and (not ok or n_in < self.chain_min_inliers):
                    key2 = jax.random.fold_in(key, 1)
                    T2, n2, m2, ok2 = self.pair(key2, prep[k - 1], prep[k])
                    if ok2 and n2 > n_in:
                        T, n_in, n_m, ok, chained = T2 @ out[k - 1]["T"], n2, m2, ok2, True
            out.append(dict(T=T, num_inliers=n_in, num_matches=n_m, ok=ok, chained=chained))
        b = self.registration.colour_centre
        return [dict(r, T=colour_to_depth_motion(r["T"], b)) for r in out]


def colour_to_depth_motion(T: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A motion (4, 4) of the colour camera -> the same motion of the depth camera, whose
    frame (same orientation) has the colour camera's centre at b (metres): t_d = t_c − (R − I) b.
    The folder's depth (and, for KinectFusion poses, its reference poses) belong to the depth
    camera; with b = 0 (a similarity registration) nothing changes."""
    if not np.any(b):
        return T
    out = np.array(T, np.float64)
    out[:3, 3] -= (out[:3, :3] - np.eye(3)) @ b
    return out


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error deg = angle of R_est R_gtᵀ, translation error m = ‖t_est − t_gt‖)."""
    angle = np.linalg.norm(so3.log_np(T_est[:3, :3] @ T_gt[:3, :3].T))
    return float(np.degrees(angle)), float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def lever_arm(results: list[dict], refs: list[np.ndarray]) -> dict:
    """Least-squares b in t_est,k − t_ref,k ≈ (I − R_ref,k) b over frames 1..T-1: the part of
    the translation error that a rotation about a point b (camera-s coordinates, metres) other
    than the camera centre explains, e.g. a rotation error of the estimate (or of the reference)
    about the scene it sees. Returns b, |b| and the median translation error before and after
    removing it (a diagnostic: nothing is corrected with it). refs: the reference poses of
    frames 0..T-1 relative to frame 0, (4, 4) each."""
    A = np.concatenate([np.eye(3) - G[:3, :3] for G in refs[1:]])
    y = np.concatenate(
        [r["T"][:3, 3] - G[:3, 3] for r, G in zip(results[1:], refs[1:], strict=True)]
    )
    b = np.linalg.lstsq(A, y, rcond=None)[0]
    before = np.linalg.norm(y.reshape(-1, 3), axis=1)
    after = np.linalg.norm((y - A @ b).reshape(-1, 3), axis=1)
    return {
        "b_m": [float(x) for x in b],
        "norm_m": float(np.linalg.norm(b)),
        "translation_median_m": float(np.median(before)),
        "translation_median_without_m": float(np.median(after)),
    }


def summary(values: np.ndarray) -> dict:
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90))}


def baseline_estimator(folder) -> Estimator:
    """The plain pipeline the acceptance compares against (fixed, not configurable)."""
    return Estimator(
        matcher=make_matcher("sift", ratio=0.85),
        depth_kwargs={"method": "nearest"},
        ransac=RansacConf(num_hypotheses=512, lo_iterations=2, min_inliers=6),
        intrinsics=folder.intrinsics,
        registration=DepthRegistration(),
        depth_intrinsics=folder.intrinsics,
        mode="direct",
    )


def make_estimator(cfg: RelativePoseConf, folder, frames) -> tuple[Estimator, dict]:
    rc = cfg.registration
    info: dict = {"mode": rc.mode}
    if rc.mode == "none":
        reg = DepthRegistration()
    elif rc.mode == "manual":
        reg = DepthRegistration(rc.scale, rc.du, rc.dv, rc.bx, rc.by)
    elif rc.mode == "auto":
        n = len(frames)
        pick = np.unique(np.linspace(0, n - 1, min(rc.num_frames, n)).round().astype(int))
        reg, fit = estimate_depth_registration(
            [frames[i].rgb for i in pick],
            [frames[i].depth for i in pick],
            folder.intrinsics,
            min_gain_px=rc.min_gain_px,
            min_gain_rel=rc.min_gain_rel,
            baseline=rc.baseline,
        )
        info.update(fit)
    else:
        raise ValueError(f"registration.mode must be auto, none or manual, got {rc.mode!r}")
    info.update(scale=reg.scale, du=reg.du, dv=reg.dv, bx=reg.bx, by=reg.by)
    mc = cfg.matcher
    if mc.name == "sift":
        matcher = make_matcher(
            "sift", ratio=mc.ratio, mutual=mc.mutual, max_features=mc.max_features
        )
    elif mc.name == "orb":
        matcher = make_matcher("orb", ratio=mc.ratio, max_features=mc.max_features or 2000)
    else:
        matcher = make_matcher(mc.name, top_k=mc.top_k)
    dc = cfg.depth
    depth_kwargs = dict(
        method=dc.method,
        window=dc.window,
        edge_threshold=dc.edge_threshold,
        min_depth=dc.min_depth,
        max_depth=dc.max_depth,
    )
    if cfg.estimator not in ("reprojection", "ku"):
        raise ValueError(f"estimator must be reprojection or ku, got {cfg.estimator!r}")
    if cfg.mode not in ("direct", "chain", "auto"):
        raise ValueError(f"mode must be direct, chain or auto, got {cfg.mode!r}")
    est = Estimator(
        matcher,
        depth_kwargs,
        cfg.ransac,
        reg.colour_intrinsics(folder.intrinsics),
        reg,
        folder.intrinsics,
        cfg.mode,
        cfg.chain_min_inliers,
        cfg.refine,
        cfg.reprojection if cfg.estimator == "reprojection" else None,
    )
    return est, info


def evaluate(results: list[dict], refs: list[np.ndarray]) -> np.ndarray:
    """(T, 2) rotation (deg), translation (m) errors against the reference poses (frame k
    relative to frame 0); row 0 is the reference (0, 0)."""
    return np.array([pose_errors(r["T"], G) for r, G in zip(results, refs, strict=True)])


def run_experiment(cfg: RelativePoseConf, out_dir: Path) -> dict:
    folder = read_rgbd_folder(
        cfg.data_dir,
        depth_scale=cfg.depth_scale,
        first=cfg.first,
        last=cfg.last,
        stride=cfg.stride,
        require_poses=True,
    )
    if len(folder) < 2:
        raise ValueError(f"need at least 2 frames, got {len(folder)} in {folder.root}")
    frames = [folder.frame(k) for k in range(len(folder))]
    t0 = time.perf_counter()
    est, reg_info = make_estimator(cfg, folder, frames)
    ours = est.run(frames)
    t_ours = time.perf_counter() - t0
    refs = [folder.relative_pose(k, 0) for k in range(len(folder))]
    err = evaluate(ours, refs)
    metrics = {
        "rotation_error_deg": summary(err[1:, 0]),
        "translation_error_m": summary(err[1:, 1]),
        "num_frames": len(frames),
        "frame_ids": [folder.ids[0], folder.ids[-1]],
        "stride": cfg.stride,
        "failed_frames": int(sum(not r["ok"] for r in ours[1:])),
        "chained_frames": int(sum(r["chained"] for r in ours[1:])),
        "mean_inliers": float(np.mean([r["num_inliers"] for r in ours[1:]])),
        "registration": reg_info,
        "lever_arm": lever_arm(ours, refs),
        "seconds": t_ours,
    }
    log.info(
        "ours: rot %s deg, trans %s m",
        metrics["rotation_error_deg"],
        metrics["translation_error_m"],
    )
    base_err = None
    if cfg.baseline:
        t0 = time.perf_counter()
        base = baseline_estimator(folder).run(frames)
        base_err = evaluate(base, refs)
        metrics["baseline"] = {
            "description": "SIFT + ratio 0.85 + nearest-pixel depth + 3-point RANSAC-Kabsch",
            "rotation_error_deg": summary(base_err[1:, 0]),
            "translation_error_m": summary(base_err[1:, 1]),
            "mean_inliers": float(np.mean([r["num_inliers"] for r in base[1:]])),
            "lever_arm": lever_arm(base, refs),
            "seconds": time.perf_counter() - t0,
        }
        metrics["ratio_to_baseline"] = {
            "rotation_median": metrics["rotation_error_deg"]["median"]
            / max(metrics["baseline"]["rotation_error_deg"]["median"], 1e-12),
            "translation_median": metrics["translation_error_m"]["median"]
            / max(metrics["baseline"]["translation_error_m"]["median"], 1e-12),
        }
        log.info(
            "baseline: rot %s deg, trans %s m; ratios %s",
            metrics["baseline"]["rotation_error_deg"],
            metrics["baseline"]["translation_error_m"],
            metrics["ratio_to_baseline"],
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "per_frame.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        head = [
            "k",
            "frame_id",
            "rotation_error_deg",
            "translation_error_m",
            "num_matches",
            "num_inliers",
            "ok",
            "chained",
        ]
        if base_err is not None:
            head += ["baseline_rotation_error_deg", "baseline_translation_error_m"]
        w.writerow(head)
        for k, r in enumerate(ours):
            row = [
                k,
                folder.ids[k],
                f"{err[k, 0]:.6f}",
                f"{err[k, 1]:.6f}",
                r["num_matches"],
                r["num_inliers"],
                int(r["ok"]),
                int(r["chained"]),
            ]
            if base_err is not None:
                row += [f"{base_err[k, 0]:.6f}", f"{base_err[k, 1]:.6f}"]
            w.writerow(row)
    metrics["config"] = OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)
    with open(out_dir / "metrics.json", "w") as fh:
        json.dump(metrics, fh, indent=2)
    if cfg.plot:
        plot_errors(out_dir / "errors.png", folder.ids, err, base_err)
    return metrics


def plot_errors(path: Path, ids, err: np.ndarray, base_err: np.ndarray | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5), constrained_layout=True)
    for a, col, lab in ((ax[0], 0, "rotation error [deg]"), (ax[1], 1, "translation error [m]")):
        a.plot(ids, err[:, col], "o-", ms=3, label="ours")
        if base_err is not None:
            a.plot(ids, base_err[:, col], "s--", ms=3, label="baseline (SIFT, nearest depth)")
        a.set_xlabel("frame")
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle("pose relative to the first frame vs. the folder's poses")
    fig.savefig(path, dpi=120)
    plt.close(fig)


@hydra.main(version_base="1.3", config_path="../conf", config_name="relative_pose")
def main(cfg) -> None:
    conf: RelativePoseConf = OmegaConf.to_object(cfg)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    m = run_experiment(conf, out_dir)
    print(json.dumps({k: m[k] for k in ("rotation_error_deg", "translation_error_m")}, indent=1))
    if "ratio_to_baseline" in m:
        print("ratio to baseline:", json.dumps(m["ratio_to_baseline"]))
    print(f"wrote {out_dir}/metrics.json")


if __name__ == "__main__":
    main()
