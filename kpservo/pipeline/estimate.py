"""Per-frame relative pose from 3-D correspondences: RANSAC-KU (+ optional ray-aware refinement).

One jitted function serves identification (vmapped over frames) and the servo loop (one frame a
step). Correspondence sets are padded to a fixed bucket size so that a changing number of
tracked points (lost tracks, re-acquisition) does not trigger recompilation.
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


@dataclasses.dataclass(frozen=True)
class PoseEstimatorConfig:
    """RANSAC-KU settings (plain values).

    Attributes:
        num_hypotheses: minimal 3-point hypotheses per frame.
        threshold_m: inlier threshold on the 3-D residual ‖Q − (R P + t)‖, metres (default
            and reason: ``geometry.ransac.DEFAULT_THRESHOLD_M``).
        min_inliers: fewer inliers than this make the estimate untrustworthy (``ok=False``).
        refine: "ray" (covariance-weighted Gauss–Newton after RANSAC; see
            kpservo.geometry.refine) or "none" (plain KU on the inliers, the paper's baseline).
        depth_sigma_rel: depth noise σ/z assumed by the ray-aware refinement.
        pixel_sigma_px: keypoint noise σ assumed by the ray-aware refinement, pixels.
        refine_iterations: Gauss–Newton steps of the refinement (each ~0.7 ms for 300 points
            on this CPU; 3 reach most of the gain from a RANSAC start).
        max_refine_deg: the refined pose is kept only if it turns the RANSAC pose by less
            than this (and does not raise the plain inlier RMS by more than 25 %).
    """

    num_hypotheses: int = 256
    threshold_m: float = DEFAULT_THRESHOLD_M
    min_inliers: int = 8
    refine: str = "ray"
    depth_sigma_rel: float = 0.02
    pixel_sigma_px: float = 0.5
    max_refine_deg: float = 1.5
    refine_iterations: int = 8

    def __post_init__(self) -> None:
        if self.num_hypotheses < 1:
            raise ValueError(f"num_hypotheses must be >= 1, got {self.num_hypotheses}")
        if not self.threshold_m > 0:
            raise ValueError(f"threshold_m must be positive, got {self.threshold_m}")
        if self.min_inliers < 3:
            raise ValueError(
                f"min_inliers must be >= 3 (a pose needs 3 points), got {self.min_inliers}"
            )
        if self.refine not in ("ray", "none"):
            raise ValueError(f"refine must be 'ray' or 'none', got {self.refine!r}")
        # "not x >= 0" (rather than "x < 0") also refuses NaN.
        for name in ("depth_sigma_rel", "pixel_sigma_px", "max_refine_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.refine_iterations < 0:
            raise ValueError(f"refine_iterations must be >= 0, got {self.refine_iterations}")


@dataclasses.dataclass(frozen=True)
class PoseEstimate:
    """NumPy view of one frame's estimate.

    Attributes:
        R: (3, 3), t: (3,) metres: p_k = R p_0 + t.
        inliers: (N,) bool over the given correspondences.
        num_inliers: int. rms: inlier residual RMS, metres. ok: trustworthy.
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    rms: float
    ok: bool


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
def _estimate(key, P0, P, valid, intr, cfg: PoseEstimatorConfig):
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


class PoseEstimator:
    """Jitted RANSAC-KU against fixed reference points, with padding to bucket sizes.

    Args:
        cfg: PoseEstimatorConfig.
        intrinsics: (4,) [fx, fy, cx, cy] for the ray-aware refinement.
        seed: base of the per-call JAX keys (call k uses fold_in(seed, k): reproducible).
    """

    def __init__(self, cfg: PoseEstimatorConfig, intrinsics: np.ndarray, seed: int = 0) -> None:
        self.cfg = cfg
        self.intr = jnp.asarray(intrinsics, jnp.float32)
        self._key = jax.random.key(seed)
        self._calls = 0

    def __call__(self, P0: np.ndarray, P: np.ndarray, valid: np.ndarray) -> PoseEstimate:
        """P0, P: (N, 3) metres (reference / current), valid: (N,) bool -> PoseEstimate."""
        P0 = np.asarray(P0, np.float32)
        P = np.asarray(P, np.float32)
        valid = np.asarray(valid, bool) & np.all(np.isfinite(P), 1) & np.all(np.isfinite(P0), 1)
        n = P0.shape[0]
        if P.shape != (n, 3) or valid.shape != (n,):
            raise ValueError(f"P0 {P0.shape}, P {P.shape}, valid {valid.shape} do not match")
        size = bucket_size(n)
        key = jax.random.fold_in(self._key, self._calls)
        self._calls += 1
        P0p = _pad(np.where(valid[:, None], P0, 0.0), size)
        Pp = _pad(np.where(valid[:, None], P, 0.0), size)
        vp = _pad(valid, size, False)
        pose, inl, nin, rms, ok = _estimate(key, P0p, Pp, vp, self.intr, self.cfg)
        R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
        return PoseEstimate(R, t, np.asarray(inl)[:n], int(nin), float(rms), bool(ok))

    def batch(self, P0: np.ndarray, P: np.ndarray, valid: np.ndarray) -> list[PoseEstimate]:
        """Frames in turn: P0 (N, 3), P (T, N, 3), valid (T, N) -> T estimates.

        A loop over the single-frame kernel rather than a vmap: on a CPU the per-frame work is
        small, and the loop reuses the servo loop's compiled function instead of compiling a
        second, batched one (~10 s here). The batch engine (kpservo.batch) vmaps instead.
        """
        P = np.asarray(P, np.float32)
        valid = np.asarray(valid, bool)
        if P.ndim != 3 or valid.shape != P.shape[:2]:
            raise ValueError(f"P must be (T, N, 3) with valid (T, N), got {P.shape}, {valid.shape}")
        return [self(P0, P[k], valid[k]) for k in range(P.shape[0])]
