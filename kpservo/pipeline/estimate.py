"""Per-frame relative pose of the body: RANSAC-KU, then a refinement (by default on pixels).

``refine="reprojection"`` (the default) is ``geometry.reprojection.estimate_pose_reprojection``:
RANSAC-KU for inliers and a start, then Levenberg–Marquardt on the reprojection error of the
reference 3D points into the current keypoints, the current depth as a weak prior, started from
the KU pose and the previous frame's pose. A stereo camera's depth error is correlated and
largely static, so a per-frame 3-D fit inherits it; the pixels do not. ``"ray"`` (a
covariance-weighted 3-D Gauss–Newton) and ``"none"`` (plain KU, the paper's) stay for ablations.

One jitted function serves identification (a loop over frames, each started from the last) and
the servo loop (one frame a step). Correspondence sets are padded to a fixed bucket size so that a
changing number of tracked points (lost tracks, re-acquisition) does not trigger recompilation.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.geometry import Pose, ransac_kabsch
from kpservo.geometry.ransac import DEFAULT_THRESHOLD_M
from kpservo.geometry.refine import RayNoise, refine_pose_ray_aware
from kpservo.geometry.reprojection import ReprojectionNoise, estimate_pose_reprojection
from kpservo.rgbd import Intrinsics

REFINE_MODES = ("reprojection", "ray", "none")


@dataclasses.dataclass(frozen=True)
class PoseEstimatorConfig:
    """RANSAC-KU settings (plain values).

    Attributes:
        num_hypotheses: minimal 3-point hypotheses per frame.
        threshold_m: inlier threshold on the 3-D residual ‖Q − (R P + t)‖, metres (default
            and reason: ``geometry.ransac.DEFAULT_THRESHOLD_M``).
        min_inliers: fewer inliers than this make the estimate untrustworthy (``ok=False``).
        refine: "reprojection" (the fit on pixels, module docstring), "ray"
            (covariance-weighted 3-D Gauss–Newton after RANSAC; kpservo.geometry.refine) or
            "none" (plain KU on the inliers, the paper's baseline).
        depth_sigma_rel: depth noise σ/z assumed by the ray-aware refinement.
        pixel_sigma_px: keypoint noise σ assumed by the refinements, pixels.
        refine_iterations: Gauss–Newton / Levenberg–Marquardt steps of the refinement.
        max_refine_deg: "ray": the refined pose is kept only if it turns the RANSAC pose by
            less than this (and does not raise the plain inlier RMS by more than 25 %).
        prior_sigma_rel: "reprojection": σ/z of the current depth as a prior (weak on purpose:
            above the sensor's per-frame error, so the pixels decide).
        cauchy_px: "reprojection": scale of the Cauchy kernel on the pixel residual, pixels.
        inlier_px: "reprojection": a correspondence whose reprojection residual is below this
            is an inlier, pixels.
    """

    num_hypotheses: int = 256
    threshold_m: float = DEFAULT_THRESHOLD_M
    min_inliers: int = 8
    refine: str = "reprojection"
    depth_sigma_rel: float = 0.02
    pixel_sigma_px: float = 0.5
    max_refine_deg: float = 1.5
    refine_iterations: int = 8
    prior_sigma_rel: float = 0.03
    cauchy_px: float = 2.0
    inlier_px: float = 3.0

    def __post_init__(self) -> None:
        if self.num_hypotheses < 1:
            raise ValueError(f"num_hypotheses must be >= 1, got {self.num_hypotheses}")
        if not self.threshold_m > 0:
            raise ValueError(f"threshold_m must be positive, got {self.threshold_m}")
        if self.min_inliers < 3:
            raise ValueError(
                f"min_inliers must be >= 3 (a pose needs 3 points), got {self.min_inliers}"
            )
        if self.refine not in REFINE_MODES:
            raise ValueError(f"refine must be one of {REFINE_MODES}, got {self.refine!r}")
        # "not x >= 0" (rather than "x < 0") also refuses NaN.
        for name in ("depth_sigma_rel", "max_refine_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("pixel_sigma_px", "prior_sigma_rel", "cauchy_px", "inlier_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.refine_iterations < 0:
            raise ValueError(f"refine_iterations must be >= 0, got {self.refine_iterations}")


# The real-time loop's settings (``scripts/bench_realtime.py``): the same estimator with 64
# hypotheses and 4 Levenberg–Marquardt steps a fit. On tracked keypoints both starts (the KU
# pose and the last frame's) are already within the basin, so LM has converged after 2–3 steps
# and the extra hypotheses find no better consensus: the twin's turn gives the default's
# rotation error (bench_realtime.py's rows), at about half the estimator's time.
REALTIME_ESTIMATOR = PoseEstimatorConfig(num_hypotheses=64, refine_iterations=4)


@dataclasses.dataclass(frozen=True)
class PoseEstimate:
    """NumPy view of one frame's estimate.

    Attributes:
        R: (3, 3), t: (3,) metres: p_k = R p_0 + t.
        inliers: (N,) bool over the given correspondences.
        num_inliers: int. rms: inlier 3-D residual RMS, metres. ok: trustworthy.
        rms_px: inlier reprojection RMS, pixels ("reprojection" only; else NaN).
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    rms: float
    ok: bool
    rms_px: float = float("nan")


def bucket_size(n: int, minimum: int = 64) -> int:
    """Smallest power of two ≥ max(n, minimum): pad sizes that bound recompilation."""
    size = minimum
    while size < n:
        size *= 2
    return size


def _pad(x: np.ndarray, size: int, fill: float = 0.0) -> np.ndarray:
    out = np.full((size,) + x.shape[1:], fill, dtype=x.dtype)
    out[: x.shape[0]] = x
    return out


@functools.partial(jax.jit, static_argnames=("cfg",))
def _estimate(base_key, call, P0, P, valid, intr, cfg: PoseEstimatorConfig):
    key = jax.random.fold_in(base_key, call)
    res = ransac_kabsch(
        key,
        P0,
        P,
        valid,
        num_hypotheses=cfg.num_hypotheses,
        threshold=cfg.threshold_m,
    )
    pose = res.pose
    if cfg.refine == "ray":
        noise = RayNoise(
            depth_rel=cfg.depth_sigma_rel,
            pixel_sigma=cfg.pixel_sigma_px,
            focal_px=0.5 * (intr[0] + intr[1]),
        )
        refined = refine_pose_ray_aware(
            P0, P, res.inliers & valid, pose, noise, iterations=cfg.refine_iterations
        )
        # Guard: the weighted optimum trusts lateral residuals ~25× more than depth ones, so a
        # step that tilts a near-planar point set costs it little; on rare frames (1 in ~20
        # sequences here) Gauss–Newton walked 10° away. Keep the refined pose only if its plain
        # inlier RMS stays within 25 % of RANSAC's (genuine refinements change it by a few %).
        use = res.inliers & valid
        w = use.astype(P.dtype)

        def rms(T):
            r = jnp.sum((P - (P0 @ T.R.T + T.t)) ** 2, axis=1)
            return jnp.sqrt(jnp.sum(w * r) / jnp.maximum(jnp.sum(w), 1.0))

        # ...and only if it turned the pose by less than max_refine_deg: plain KU is already
        # within ~1° (p90) here, so a larger turn is the refinement wandering, not correcting.
        cos_turn = 0.5 * (jnp.sum(refined.R * pose.R) - 1.0)
        small_turn = cos_turn >= jnp.cos(jnp.deg2rad(cfg.max_refine_deg))
        keep = (rms(refined) <= 1.25 * rms(pose) + 1e-4) & small_turn
        pose = Pose(jnp.where(keep, refined.R, pose.R), jnp.where(keep, refined.t, pose.t))
    ok = res.ok & (res.num_inliers >= cfg.min_inliers)
    # an untrustworthy estimate reports what RANSAC's own ok=False does: no inliers, identity
    eye = jnp.eye(3, dtype=pose.R.dtype)
    pose = Pose(jnp.where(ok, pose.R, eye), jnp.where(ok, pose.t, jnp.zeros_like(pose.t)))
    num = jnp.where(ok, res.num_inliers, 0)
    return pose, res.inliers & ok, num, jnp.where(ok, res.rms, 0.0), ok


@functools.partial(jax.jit, static_argnames=("cfg",))
def _estimate_reprojection(base_key, call, P0, uv, z, valid, intr, prev_R, prev_t, prev_ok, cfg):
    # The call's key is folded in here, not on the host: one dispatch per frame, not two.
    key = jax.random.fold_in(base_key, call)
    res = estimate_pose_reprojection(
        key, P0, uv, z, valid, intr[:4], Pose(prev_R, prev_t), prev_ok,
        num_hypotheses=cfg.num_hypotheses, threshold=cfg.threshold_m,
        min_inliers=cfg.min_inliers, iterations=cfg.refine_iterations, inlier_px=cfg.inlier_px,
        noise=ReprojectionNoise.default(cfg.pixel_sigma_px, cfg.prior_sigma_rel, cfg.cauchy_px),
    )  # fmt: skip
    return res.pose, res.inliers, res.num_inliers, res.rms_m, res.ok, res.rms_px


class PoseEstimator:
    """Jitted pose estimation against reference points, with padding to bucket sizes.

    With ``refine="reprojection"`` the estimator keeps the last trusted pose as a second start
    of the next call (``reset`` forgets it; ``prev=`` overrides it for one call).

    The pixel fit is a pinhole fit (``geometry.reprojection`` with K only). Given the camera's
    ``Intrinsics`` with a lens model, the estimator undistorts the keypoints ``uv`` it is
    handed (raw pixels, as tracked) into the pinhole pixels of the same rays before the fit,
    so the residual compares undistorted points; the 3-D points must then come from
    ``vision.camera.frame_points`` / ``back_project`` with the same intrinsics (undistorted
    rays). A (4,) array, or intrinsics without distortion, is the pinhole as before.

    Args:
        cfg: PoseEstimatorConfig.
        intrinsics: the camera the points come from: ``Intrinsics`` (its lens is used), or a
            (4,) [fx, fy, cx, cy] array (pinhole).
        seed: base of the per-call JAX keys (call k uses fold_in(seed, k): reproducible).
    """

    def __init__(
        self, cfg: PoseEstimatorConfig, intrinsics: Intrinsics | np.ndarray, seed: int = 0
    ) -> None:
        self.cfg = cfg
        lens = isinstance(intrinsics, Intrinsics) and not intrinsics.is_pinhole
        self.lens: Intrinsics | None = intrinsics if lens else None
        if isinstance(intrinsics, Intrinsics):
            intrinsics = intrinsics.as_array()
        self.intr = jnp.asarray(intrinsics, jnp.float32)
        self._key = jax.random.key(seed)
        self._calls = 0
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        """Forget the last pose (a new sequence, a new reference)."""
        self._prev = None

    def __call__(
        self,
        P0: np.ndarray,
        P: np.ndarray,
        valid: np.ndarray,
        uv: np.ndarray | None = None,
        seen: np.ndarray | None = None,
        prev: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> PoseEstimate:
        """The pose of the current frame relative to the reference.

        Args:
            P0: (N, 3) reference points, metres. P: (N, 3) current back-projected points.
            valid: (N,) bool, rows of P0 and P to use.
            uv: (N, 2) current keypoints, raw pixels ("reprojection"; undistorted here when
                the estimator has a lens model; default: P projected with the pinhole K).
            seen: (N,) bool, keypoints tracked in the current frame, with or without a depth
                reading ("reprojection": those without take part in the pixel fit; default
                ``valid``).
            prev: (R, t), a start for this call instead of the last trusted pose.
        """
        P0 = np.asarray(P0, np.float32)
        P = np.asarray(P, np.float32)
        n = P0.shape[0]
        valid = np.asarray(valid, bool)
        if P.shape != (n, 3) or valid.shape != (n,):
            raise ValueError(f"P0 {P0.shape}, P {P.shape}, valid {valid.shape} do not match")
        ok0 = np.all(np.isfinite(P0), 1)
        valid = valid & np.all(np.isfinite(P), 1) & ok0
        size = bucket_size(n)
        call = np.uint32(self._calls)  # the key of call k is fold_in(seed, k), folded in jit
        self._calls += 1
        if self.cfg.refine != "reprojection":
            P0p = _pad(np.where(valid[:, None], P0, 0.0), size)
            Pp = _pad(np.where(valid[:, None], P, 0.0), size)
            vp = _pad(valid, size, False)
            out = _estimate(self._key, call, P0p, Pp, vp, self.intr, self.cfg)
            pose, inl, nin, rms, ok = jax.device_get(out)  # one transfer for all outputs
            R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
            return PoseEstimate(R, t, inl[:n], int(nin), float(rms), bool(ok))
        if uv is None:
            fx, fy, cx, cy = (float(x) for x in np.asarray(self.intr)[:4])
            Ps = np.where(valid[:, None], P, np.float32([0.0, 0.0, 1.0]))
            uv = np.stack([fx * Ps[:, 0] / Ps[:, 2] + cx, fy * Ps[:, 1] / Ps[:, 2] + cy], 1)
        elif self.lens is not None:
            if np.shape(uv) != (n, 2):
                raise ValueError(f"uv must be ({n}, 2), got {np.shape(uv)}")
            uv = self.lens.undistort_points(uv)  # NaN (no ray) leaves ``seen`` below
        uv = np.asarray(uv, np.float32)
        if uv.shape != (n, 2):
            raise ValueError(f"uv must be ({n}, 2), got {uv.shape}")
        seen = valid if seen is None else (np.asarray(seen, bool) | valid)
        seen = seen & ok0 & np.all(np.isfinite(uv), 1)
        z = np.where(valid, P[:, 2], 0.0).astype(np.float32)
        prev = self._prev if prev is None else prev
        prev_ok = prev is not None
        pR, pt = prev if prev_ok else (np.eye(3), np.zeros(3))
        # NumPy arguments go to the compiled function as they are (no eager jnp.asarray
        # dispatches), and the outputs come back in one device_get: on a CPU each eager op or
        # separate transfer costs tens of µs, ~1 ms a frame in all before this.
        out = _estimate_reprojection(
            self._key, call, _pad(np.where(seen[:, None], P0, 0.0), size),
            _pad(np.where(seen[:, None], uv, 0.0), size), _pad(z, size), _pad(seen, size, False),
            self.intr, np.asarray(pR, np.float32), np.asarray(pt, np.float32),
            np.bool_(prev_ok), self.cfg,
        )  # fmt: skip
        pose, inl, nin, rms, ok, rms_px = jax.device_get(out)
        R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
        if bool(ok):
            self._prev = (R, t)
        return PoseEstimate(R, t, inl[:n], int(nin), float(rms), bool(ok), float(rms_px))

    def batch(
        self,
        P0: np.ndarray,
        P: np.ndarray,
        valid: np.ndarray,
        uv: np.ndarray | None = None,
        seen: np.ndarray | None = None,
    ) -> list[PoseEstimate]:
        """Frames in turn, each started from the last: P0 (N, 3), P (T, N, 3), valid (T, N),
        uv (T, N, 2) and seen (T, N) as in ``__call__`` -> T estimates.

        A loop over the single-frame kernel rather than a vmap: on a CPU the per-frame work is
        small, the loop reuses the servo loop's compiled function instead of compiling a
        second, batched one (~10 s here), and each frame starts from the last frame's pose.
        The batch engine (kpservo.batch) vmaps instead.
        """
        P = np.asarray(P, np.float32)
        valid = np.asarray(valid, bool)
        if P.ndim != 3 or valid.shape != P.shape[:2]:
            raise ValueError(f"P must be (T, N, 3) with valid (T, N), got {P.shape}, {valid.shape}")
        for name, x, tail in (("uv", uv, (2,)), ("seen", seen, ())):
            if x is not None and np.shape(x) != P.shape[:2] + tail:
                raise ValueError(f"{name} must be {P.shape[:2] + tail}, got {np.shape(x)}")
        self.reset()
        return [
            self(
                P0, P[k], valid[k],
                None if uv is None else uv[k], None if seen is None else seen[k],
            )
            for k in range(P.shape[0])
        ]  # fmt: skip
