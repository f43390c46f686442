"""Pose of every frame of a window relative to its first frame, from matched keypoints.

``Estimator`` is one configured estimator (matcher + depth sampling + a fit + the depth
registration); ``run`` poses frames 1..T-1 against frame 0, directly, by chaining through the
previous frame, or directly with chaining as the fallback (``mode``). ``make_estimator`` builds
ours from the app's config, ``baseline_estimator`` the fixed plain pipeline it is compared with.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from kpservo.pipeline.relpose.config import (
    RansacConf,
    RefineConf,
    RelativePoseConf,
    ReprojectionConf,
)
from kpservo.pipeline.relpose.fit import fit_pose, fit_pose_reprojection, refine_pose_ray
from kpservo.rgbd import Intrinsics, RGBDFrame
from kpservo.vision.camera import (
    DepthRegistration,
    back_project,
    estimate_depth_registration,
    sample_depth,
)
from kpservo.vision.io import RGBDFolder
from kpservo.vision.matchers import make_matcher

MODES = ("direct", "chain", "auto")
ESTIMATORS = ("reprojection", "ku")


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

    def fit_pixels(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw keypoints (N, 2) -> (the ideal pinhole pixels of their rays, the pixel fit's
        input (N, 2) float64, 0 where the lens has no ray; (N,) bool, has a ray). Without a
        lens the keypoints themselves."""
        uv = np.asarray(uv, np.float64)
        if self.intrinsics.is_pinhole:
            return uv, np.ones(len(uv), bool)
        ideal = self.intrinsics.undistort_points(uv)
        ok = np.all(np.isfinite(ideal), axis=1)
        return np.where(ok[:, None], ideal, 0.0), ok

    def prepare(self, frame: RGBDFrame):
        """-> (features of the colour image, depth registered to it)."""
        depth = self.registration.warp_depth(frame.depth, self.depth_intrinsics)
        return self.matcher.detect(frame.rgb), depth

    def pair(self, key, a, b, prev=None):
        """(features, depth) of frames a and b -> (T_b_a (4, 4), num_inliers, num_matches, ok);
        prev: (4, 4) a guess of T_b_a (the reprojection fit's second start) or None.

        Depth is read at the raw keypoints (the depth map lies on the raw colour grid);
        back-projection scales the undistorted ray (``back_project``) and the pixel fit gets
        undistorted keypoints (``fit_pixels``), so with a lens every fit is the pinhole one on
        ideal pixels."""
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
            uv, ray = self.fit_pixels(m.kpts1)
            shift = np.linalg.norm(uv - self.fit_pixels(m.kpts0)[0], axis=1)
            T, inl, ok = fit_pose_reprojection(
                key, Pa, uv, np.where(vb & ray, zb, 0.0), va & ray, self.intrinsics,
                prev if pc.use_prev else None, self.ransac, pc, shift,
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

    def run(self, frames: list[RGBDFrame]) -> list[dict]:
        """Poses of frames[k] relative to frames[0] -> per-frame dicts (k = 0 included):
        ``T`` (4, 4), ``num_inliers``, ``num_matches``, ``ok``, ``chained``. The motion of the
        depth camera where the registration has a baseline (``colour_to_depth_motion``), else
        of the colour camera (the same camera then)."""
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
                    # frame 0 gives too little: through the previous frame, if that is better
                    key2 = jax.random.fold_in(key, 1)
                    T2, n2, m2, ok2 = self.pair(key2, prep[k - 1], prep[k])
                    if ok2 and n2 > n_in:
                        T, n_in, n_m, ok, chained = T2 @ out[k - 1]["T"], n2, m2, ok2, True
            out.append(dict(T=T, num_inliers=n_in, num_matches=n_m, ok=ok, chained=chained))
        b = self.registration.colour_centre
        return [dict(r, T=colour_to_depth_motion(r["T"], b)) for r in out]


def folder_intrinsics(folder: RGBDFolder, lens: bool = True) -> Intrinsics:
    """The folder's intrinsics with its lens (``camera-distortion.txt``) or, lens=False, the
    pinhole of the same K (a control: raw keypoints taken as ideal ones)."""
    return folder.intrinsics if lens else folder.intrinsics.pinhole()


def baseline_estimator(folder: RGBDFolder, lens: bool = True) -> Estimator:
    """The plain pipeline the acceptance compares against (fixed, not configurable): SIFT +
    Lowe ratio 0.85 + nearest-pixel depth + 3-point RANSAC-Kabsch, colour and depth taken as
    registered, the folder's intrinsics and the same lens model as ours (``lens``: the app's
    ``lens`` setting; keypoints undistorted before back-projection, depth read at the raw
    pixel)."""
    intrinsics = folder_intrinsics(folder, lens)
    return Estimator(
        matcher=make_matcher("sift", ratio=0.85),
        depth_kwargs={"method": "nearest"},
        ransac=RansacConf(num_hypotheses=512, lo_iterations=2, min_inliers=6),
        intrinsics=intrinsics,
        registration=DepthRegistration(),
        depth_intrinsics=intrinsics,
        mode="direct",
    )


def fit_registration(
    cfg: RelativePoseConf, intrinsics: Intrinsics, frames: list[RGBDFrame]
) -> tuple[DepthRegistration, dict]:
    """The depth → colour registration that ``cfg.registration`` asks for -> (registration,
    what metrics.json records of it: the mode, the fit and its gate where fitted, the values)."""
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
            intrinsics,
            min_gain_px=rc.min_gain_px,
            min_gain_rel=rc.min_gain_rel,
            baseline=rc.baseline,
        )
        info.update(fit)
    else:
        raise ValueError(f"registration.mode must be auto, none or manual, got {rc.mode!r}")
    info.update(scale=reg.scale, du=reg.du, dv=reg.dv, bx=reg.bx, by=reg.by)
    return reg, info


def _matcher(cfg: RelativePoseConf):
    mc = cfg.matcher
    if mc.name == "sift":
        return make_matcher("sift", ratio=mc.ratio, mutual=mc.mutual, max_features=mc.max_features)
    if mc.name == "orb":
        return make_matcher("orb", ratio=mc.ratio, max_features=mc.max_features or 2000)
    return make_matcher(mc.name, top_k=mc.top_k)


def make_estimator(
    cfg: RelativePoseConf, folder: RGBDFolder, frames: list[RGBDFrame]
) -> tuple[Estimator, dict]:
    """Ours, as ``cfg`` sets it -> (estimator, the registration's record for metrics.json).
    folder: the window (its intrinsics are the raw depth maps', its lens the colour camera's,
    used where ``cfg.lens``); frames: its frames, loaded (the registration is fitted to them)."""
    intrinsics = folder_intrinsics(folder, cfg.lens)
    reg, info = fit_registration(cfg, intrinsics, frames)
    matcher = _matcher(cfg)
    dc = cfg.depth
    depth_kwargs = dict(
        method=dc.method,
        window=dc.window,
        edge_threshold=dc.edge_threshold,
        min_depth=dc.min_depth,
        max_depth=dc.max_depth,
    )
    if cfg.estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be reprojection or ku, got {cfg.estimator!r}")
    if cfg.mode not in MODES:
        raise ValueError(f"mode must be direct, chain or auto, got {cfg.mode!r}")
    # The folder's lens is the colour camera's (the registration moves the depth onto the
    # colour grid, not the lens): the colour intrinsics keep it.
    colour = reg.colour_intrinsics(intrinsics)
    colour = dataclasses.replace(colour, distortion=intrinsics.distortion)
    est = Estimator(
        matcher,
        depth_kwargs,
        cfg.ransac,
        colour,
        reg,
        intrinsics,
        cfg.mode,
        cfg.chain_min_inliers,
        cfg.refine,
        cfg.reprojection if cfg.estimator == "reprojection" else None,
    )
    return est, info
