"""The Sphero RVR+ on the generic pipeline (paper Section III-B, and beyond it).

The RVR+ is nonholonomic and underactuated (u = [v m/s, ω rad/s] drives three planar DoF), so
the square-M decoupled PD of ``pipeline.servo`` does not apply. What this module adds:

- **Excitation**: the paper's sequences, straight at constant v (T = 16) and turn in place at
  constant ω, slightly more than one turn (T = 36).
- **Identification** (``identify_rvr``): ``identify_from_frames`` plus two RVR-specific fixes.
  (1) The axis-angle coordinate of a turn of more than 180° wraps (so3.log gives θ ≤ π): the PCA
  does not mind (every r_k stays parallel to the axis, the sign flips at π: still rank 1), but
  the increments q_{k+1} − q_k jump by 2π, so M is refitted on the unwrapped coordinate.
  (2) A straight drive barely rotates, so the pivot of the pivot-compensated translation is
  unobservable there (a 1 mm pose error over 0.05 rad moves it by 2 cm); below
  ``pivot_min_rotation_deg`` of rotation the pivot is pinned to the keypoint centroid, i.e. the
  translation is the displacement of the body's centre.
- **1-DoF servo** (``AxisServo``): PD on one scalar configuration (distance along the discovered
  translation axis, or angle about the discovered rotation axis) through the matching entry of
  the fitted (d × 2) M, the other input held at 0. Rotation goals are reached by the shortest
  turn and the angle is unwrapped step by step, so a goal across ±180° is not a 360° detour.
- **Planar servo** (``PlanarServo``): a goal pose (x, y, heading) by turn–drive–turn through the
  two discovered 1-DoF spaces. Brockett (1983) rules out one smooth time-invariant feedback for
  a nonholonomic base, so the plan switches between 1-DoF PD segments: turn to face the goal,
  drive to it, turn to the goal heading, and re-plan when the residual is above tolerance.
- **Analysis** (``analyse_sequence``): per method (XFeat+RotRef, LK, SIFT) the Table I/II
  figures of one recorded sequence.
- **Safety** for the run script: ``SafeActuator`` (velocity caps, duration limit, workspace
  check, e-stop) and ``EStop`` (stdin key listener).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from kpservo.control.pd import make_pd_controller, pd_init, pd_restart, pd_step
from kpservo.identify import discover_config_space, fit_input_map_report
from kpservo.pipeline.estimate import PoseEstimate, PoseEstimator, PoseEstimatorConfig
from kpservo.pipeline.identification import (
    DepthSamplingConfig,
    Identification,
    IdentificationConfig,
    identify_from_frames,
    record_excitation,
)
from kpservo.pipeline.servo import apply_and_capture, describe_error, first_frame, safe_stop
from kpservo.vision.camera import RGBDFrame, frame_points
from kpservo.vision.matchers import make_matcher
from kpservo.vision.matchers.protocol import Features, MatcherBase
from kpservo.vision.trackers import make_tracker

KINDS = ("translation", "rotation")
INPUT_OF_DOF = {"translation": 0, "rotation": 1}  # u = [v, ω]
SLOT_OF_DOF = {"translation": 0, "rotation": 3}  # first entry of q_t / q_r in the (6,) layout


def wrap_angle(a):
    """Angle(s) in radians -> the same in (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, np.float64), 2 * np.pi)


# ---- excitation ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExcitationConfig:
    """The paper's single-DoF sequences (Section III-B); constant commands.

    Attributes:
        kind: "translation" (straight) or "rotation" (turn in place).
        steps: T; None = the paper's 16 (translation) / 36 (rotation).
        linear_m_s: forward speed of a translation sequence, m/s. 0.3 m/s (48 cm over T = 16 at
            10 Hz) keeps the body's image motion at ~15 px/frame, which pyramidal LK follows on
            the twin's texture; 0.47 m/s (the paper's ~75 cm) loses most tracks by mid-way.
        turns: full turns commanded over a rotation sequence ("slightly more than one").
        dt_s: control interval, seconds (10 fps camera).
        reverse: drive backwards / turn clockwise.
    """

    kind: str = "translation"
    steps: int | None = None
    linear_m_s: float = 0.3
    turns: float = 1.05
    dt_s: float = 0.1
    reverse: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.steps is not None and self.steps < 3:
            raise ValueError(f"steps must be >= 3 (identification needs 3), got {self.steps}")
        if not (self.dt_s > 0 and self.linear_m_s > 0 and self.turns > 0):
            raise ValueError("dt_s, linear_m_s and turns must be positive")

    @property
    def num_steps(self) -> int:
        return self.steps if self.steps is not None else (16 if self.kind == "translation" else 36)

    def commands(self) -> np.ndarray:
        """(T, 2) constant commands [v m/s, ω rad/s]."""
        T = self.num_steps
        sign = -1.0 if self.reverse else 1.0
        if self.kind == "translation":
            u = np.array([sign * self.linear_m_s, 0.0])
        else:
            u = np.array([0.0, sign * 2 * np.pi * self.turns / (T * self.dt_s)])
        return np.tile(u, (T, 1))


def infer_kind(commands: np.ndarray) -> str:
    """(T, 2) commands -> the kind whose input dominates ("translation" if |v| ≥ 0.1 m/s·|ω|
    in RMS: 0.1 m is roughly the RVR's half-length, the lever that makes the two comparable)."""
    c = np.asarray(commands, np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] == 0:
        raise ValueError(f"commands must be (T, 2) [v, ω], got {c.shape}")
    rms = np.sqrt(np.mean(c**2, axis=0))
    if not np.any(rms > 0):
        raise ValueError("all commands are zero: neither a translation nor a rotation sequence")
    return "translation" if rms[0] >= 0.1 * rms[1] else "rotation"


# ---- identification -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RVRIdentifyConfig:
    """Identification of one RVR sequence.

    Attributes:
        ident: the generic stage's settings (tracker, seeds, depth, RANSAC-KU, rank threshold).
        pivot_min_rotation_deg: below this RMS rotation the pivot is pinned to the keypoint
            centroid (see module docstring).
    """

    ident: IdentificationConfig = dataclasses.field(default_factory=IdentificationConfig)
    pivot_min_rotation_deg: float = 5.0


def _unwrap_rotation(qd: np.ndarray, d_t: int, d_r: int) -> np.ndarray:
    """(T+1, d) trimmed q -> the same with a single rotation coordinate unwrapped in time."""
    qd = np.array(qd, np.float64)
    if d_r == 1:
        qd[:, d_t] = np.unwrap(qd[:, d_t])
    return qd


def identify_rvr(
    frames: Sequence[RGBDFrame],
    commands: np.ndarray,
    dt: float,
    cfg: RVRIdentifyConfig | None = None,
) -> Identification:
    """Identify the active DoF of one RVR sequence: frames I_0..I_T, commands (T, 2) [v, ω].

    Returns the generic ``Identification`` with its space re-discovered (pivot rule above),
    ``q`` (T+1, 6) with an unwrapped rotation coordinate, and ``M`` (d, 2) refitted on it.
    ``fit`` gains ``kind`` (the commanded kind) and ``axis`` (the 1-DoF model, see ``AxisModel``).
    """
    cfg = cfg or RVRIdentifyConfig()
    commands = np.asarray(commands, np.float64)
    if commands.ndim != 2 or commands.shape[1] != 2:
        raise ValueError(f"RVR commands must be (T, 2) [v m/s, ω rad/s], got {commands.shape}")
    kind = infer_kind(commands)
    ident = identify_from_frames(frames, commands, dt, cfg.ident)
    R = jnp.asarray(ident.rotations, jnp.float32)
    t = jnp.asarray(ident.translations, jnp.float32)
    ok = np.asarray(ident.pose_ok, bool)
    centroid = np.asarray(ident.P0, np.float64)[np.asarray(ident.valid0, bool)].mean(axis=0)
    rot_rms = float(np.asarray(ident.space.rms_r)[0])
    pin = rot_rms < math.radians(cfg.pivot_min_rotation_deg)
    space = discover_config_space(
        R, t, ratio_threshold=cfg.ident.ratio_threshold,
        translation_origin=cfg.ident.translation_origin,
        ref_centroid=jnp.asarray(centroid, jnp.float32), valid=jnp.asarray(ok),
        # λ ≫ tr(G): the regulariser wins, pivot = centroid (pinned).
        pivot_reg_abs=1e6 if pin else 1e-6,
    )  # fmt: skip
    q = np.asarray(space.to_configs(R, t), np.float64)
    d_t, d_r = space.d_t, space.d_r
    qd = _unwrap_rotation(np.asarray(space.trim(jnp.asarray(q))), d_t, d_r)
    q[:, :d_t] = qd[:, :d_t]
    q[:, 3 : 3 + d_r] = qd[:, d_t:]
    step_ok = ok[:-1] & ok[1:]
    fit = fit_input_map_report(
        jnp.asarray(qd, jnp.float32), jnp.asarray(commands, jnp.float32), dt,
        valid=jnp.asarray(step_ok), robust=cfg.ident.robust_fit,
    )  # fmt: skip
    M = np.asarray(fit.M, np.float64)
    info = {
        "cond": float(fit.cond),
        "residual_rms": float(fit.residual_rms),
        "rank": int(fit.rank),
        "ok": bool(fit.ok),
        "num_samples": int(fit.num_samples),
        "kind": kind,
        "pivot_pinned": bool(pin),
    }
    ident = dataclasses.replace(ident, space=space, q=q, M=M, fit=info)
    try:
        info["axis"] = AxisModel.from_identification(ident, kind).to_dict()
    except ValueError as e:  # the commanded DoF was not found: keep the reason in the record
        info["axis_error"] = str(e)
    return ident


def identify_recording(path: str | Path, cfg: RVRIdentifyConfig | None = None) -> Identification:
    """``identify_rvr`` on a recording folder (frames + the recorded ``apply`` commands)."""
    frames, commands, meta = load_sequence(path)
    dt = float(meta.get("dt_s", 0.1))
    return identify_rvr(frames, commands, dt, cfg)


@dataclasses.dataclass(frozen=True)
class AxisModel:
    """One discovered DoF and its input: ṡ = gain · u[input_index].

    Attributes:
        dof: "translation" (s = q_t[0], metres) or "rotation" (s = q_r[0], radians).
        row: row of the (d × 2) M for s. input_index: 0 (v) or 1 (ω).
        gain: M[row, input_index] (m per m, or rad per rad).
        axis: (3,) the discovered direction in the camera frame (axes_t[:, 0] or axes_r[:, 0]).
        sigma_ratio: σ1/σ2 of that PCA.
    """

    dof: str
    row: int
    input_index: int
    gain: float
    axis: tuple[float, float, float]
    sigma_ratio: float

    @staticmethod
    def from_identification(ident: Identification, dof: str | None = None) -> AxisModel:
        dof = dof or ident.fit.get("kind") or infer_kind(ident.commands)
        if dof not in KINDS:
            raise ValueError(f"dof must be one of {KINDS}, got {dof!r}")
        d_t, d_r = ident.dims
        if dof == "translation" and d_t < 1:
            raise ValueError("no translational DoF was discovered in this identification")
        if dof == "rotation" and d_r < 1:
            raise ValueError("no rotational DoF was discovered in this identification")
        row = 0 if dof == "translation" else d_t
        col = INPUT_OF_DOF[dof]
        M = np.asarray(ident.M, np.float64)
        if M.shape != (d_t + d_r, 2):
            raise ValueError(f"M must be ({d_t + d_r}, 2) for the RVR, got {M.shape}")
        gain = float(M[row, col])
        if not (np.isfinite(gain) and abs(gain) > 1e-6):
            raise ValueError(
                f"the fitted M has no usable {dof} gain ({gain}): was that input excited?"
            )
        space = ident.space
        axes = np.asarray(space.axes_t if dof == "translation" else space.axes_r)
        sv = np.asarray(
            space.singular_values_t if dof == "translation" else space.singular_values_r
        )
        return AxisModel(dof, row, col, gain, tuple(float(x) for x in axes[:, 0]),
                         float(sv[0] / max(sv[1], 1e-30)))  # fmt: skip

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def slot(self) -> int:
        return SLOT_OF_DOF[self.dof]


# ---- re-identification (per-frame matching against I_0) -----------------------------------


class CropMatcher(MatcherBase):
    """Any matcher, detecting only in the bounding box of the mask (plus a margin).

    XFeat's cost scales with the image it sees: a 640×400 frame in which the RVR covers ~4 %
    costs ~5× a crop around it, with the same keypoints inside the mask.
    """

    def __init__(self, base: MatcherBase, margin_px: int = 16) -> None:
        self.base = base
        self.margin = int(margin_px)
        self.name = base.name

    def detect(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        if mask is None or not np.any(mask):
            return self.base.detect(image, mask)
        h, w = image.shape[:2]
        ys, xs = np.nonzero(mask)
        m = self.margin
        y0, y1 = max(int(ys.min()) - m, 0), min(int(ys.max()) + m + 1, h)
        x0, x1 = max(int(xs.min()) - m, 0), min(int(xs.max()) + m + 1, w)
        # XFeat needs ≥ 32 px a side; grow small boxes.
        y0, y1 = _grow(y0, y1, 64, h)
        x0, x1 = _grow(x0, x1, 64, w)
        f = self.base.detect(np.ascontiguousarray(image[y0:y1, x0:x1]),
                             np.ascontiguousarray(mask[y0:y1, x0:x1]))  # fmt: skip
        kpts = (f.kpts + np.array([x0, y0], np.float32)).astype(np.float32)
        return Features(kpts, f.desc, f.scores, (w, h))

    def match_features(self, f0: Features, f1: Features):
        return self.base.match_features(f0, f1)


def _grow(a: int, b: int, size: int, limit: int) -> tuple[int, int]:
    if b - a >= size:
        return a, b
    c = (a + b) // 2
    a = max(0, min(c - size // 2, limit - size))
    return a, min(limit, a + size)


REID_METHODS = ("sift", "orb", "xfeat", "xfeat+lighterglue", "xfeat+rotref", "sift+rotref")


class Reidentifier:
    """Matches frames to a fixed reference image I_0 (inside the body mask).

    Args:
        method: "sift", "orb", "xfeat", "xfeat+lighterglue", or "<base>+rotref" (the base
            wrapped in RotRefMatcher with ``num_refs`` rotated references; paper: XFeat, 12).
        reference: I_0 (H, W, 3) uint8. mask: (H, W) bool, the body in I_0.
        crop_margin_px: detect only around the masks (see CropMatcher); None = whole image.
        use_2d_inliers: "+rotref" only: keep the best reference's 2-D RANSAC inliers.
    """

    def __init__(
        self,
        method: str,
        reference: np.ndarray,
        mask: np.ndarray | None,
        *,
        num_refs: int = 12,
        crop_margin_px: int | None = 16,
        matcher_kwargs: dict | None = None,
        use_2d_inliers: bool = True,
    ) -> None:
        if method not in REID_METHODS:
            raise ValueError(f"unknown re-identification method {method!r}; use {REID_METHODS}")
        self.method = method
        self.use_2d_inliers = bool(use_2d_inliers)
        base_name, rotref = (method[: -len("+rotref")], True) if method.endswith("+rotref") else (
            method, False)  # fmt: skip
        base = make_matcher(base_name, **(matcher_kwargs or {}))
        if crop_margin_px is not None:
            base = CropMatcher(base, crop_margin_px)
        self.base = base
        self.rotref = None
        if rotref:
            from kpservo.vision.rotref import RotRefMatcher

            self.rotref = RotRefMatcher(base, num_refs=num_refs)
            self.ref_features = self.rotref.set_reference(reference, mask)
        else:
            self.ref_features = base.detect(reference, mask)

    def match(
        self, image: np.ndarray, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame -> (idx0 (M,) I_0 keypoint ids, kpts0 (M, 2), kpts1 (M, 2) pixels)."""
        if self.rotref is not None:
            res = self.rotref.match(image, mask)
            m = res.matches
            # Keep the chosen reference's 2-D RANSAC inliers: the plate is planar, so its
            # homography is exact, and XFeat's looser matches (a few px off) would otherwise
            # pass the 2 cm 3-D threshold and tilt the pose.
            if self.use_2d_inliers and res.inliers.sum() >= 3:
                m = m.subset(res.inliers)
        else:
            m = self.base.match_features(self.ref_features, self.base.detect(image, mask))
        return m.idx0, m.kpts0, m.kpts1


# ---- pose tracking against I_0 (acquire by matching, then track) --------------------------


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    """How the servo loops measure the pose of every frame relative to I_0.

    Attributes:
        matcher: re-identification method for acquisition (see Reidentifier); SIFT is
            rotation-invariant, which an in-place turn needs.
        tracker: temporal tracker between acquisitions ("lk", "lk_anchored").
        depth: depth sampling at keypoints. estimator: RANSAC-KU settings.
        reacquire_fraction: re-match against I_0 when fewer than this fraction of the
            acquired inliers are still inliers (tracks die during long turns).
        min_inliers: fewer inliers than this count as a lost pose.
        seed: RANSAC key base.
    """

    matcher: str = "sift"
    tracker: str = "lk"
    depth: DepthSamplingConfig = dataclasses.field(default_factory=DepthSamplingConfig)
    estimator: PoseEstimatorConfig = dataclasses.field(default_factory=PoseEstimatorConfig)
    reacquire_fraction: float = 0.3
    min_inliers: int = 12
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.reacquire_fraction < 1:
            raise ValueError(
                f"reacquire_fraction must lie in [0, 1), got {self.reacquire_fraction}"
            )
        if self.min_inliers < 3:
            raise ValueError(f"min_inliers must be >= 3, got {self.min_inliers}")


class PoseTracker:
    """Relative pose (R, t) of the body in each new frame w.r.t. the identification's I_0.

    ``acquire`` matches the frame to I_0 and keeps the RANSAC inliers as S'; ``update`` tracks
    S' into the next frame and re-acquires when too few inliers remain. Returns None when the
    pose cannot be trusted.
    """

    def __init__(self, ident: Identification, cfg: TrackingConfig | None = None) -> None:
        self.ident = ident
        self.cfg = cfg = cfg or TrackingConfig()
        self.reid = Reidentifier(cfg.matcher, ident.reference.rgb, ident.body_mask)
        self.estimator = PoseEstimator(
            cfg.estimator, ident.reference.intrinsics.as_array(), seed=cfg.seed
        )
        self._depth_kw = cfg.depth.kwargs()
        self._tracker = None
        self._P0: np.ndarray | None = None
        self._n_acquired = 0
        self.acquisitions = 0
        self.tracker_hook: Callable[[Any], Any] | None = None  # wraps every new tracker

    def acquire(self, frame: RGBDFrame) -> PoseEstimate | None:
        _, kpts0, kpts1 = self.reid.match(frame.rgb, None)
        if len(kpts0) < 3:
            return None
        P0, v0 = frame_points(self.ident.reference, kpts0, **self._depth_kw)
        P1, v1 = frame_points(frame, kpts1, **self._depth_kw)
        est = self.estimator(P0, P1, v0 & v1)
        self.acquisitions += 1
        if not est.ok or est.num_inliers < self.cfg.min_inliers:
            return None  # keep the current tracks, if any
        keep = est.inliers
        self._P0 = P0[keep]
        tracker = make_tracker(self.cfg.tracker)
        self._tracker = self.tracker_hook(tracker) if self.tracker_hook else tracker
        self._tracker.reset(frame.rgb, kpts1[keep])
        self._n_acquired = int(keep.sum())
        return est

    def update(self, frame: RGBDFrame) -> PoseEstimate | None:
        """Track S' into ``frame``; re-acquire when lost or thinned out."""
        if self._tracker is None:
            return self.acquire(frame)
        uv, vis = self._tracker.step(frame.rgb)
        P, valid = frame_points(frame, uv, **self._depth_kw)
        est = self.estimator(self._P0, P, valid & vis)
        good = est.ok and est.num_inliers >= self.cfg.min_inliers
        if good and est.num_inliers >= self.cfg.reacquire_fraction * self._n_acquired:
            return est
        again = self.acquire(frame)
        if again is not None:
            return again
        return est if good else None  # thinned out but still trustworthy: keep tracking


# ---- 1-DoF servo -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AxisServoConfig:
    """The 1-DoF PD along a discovered axis: u_axis = (kp e + kd ė) / (gain · dt) per step.

    Attributes:
        tracking: pose measurement (see TrackingConfig).
        kp, kd, derivative_alpha: per-step gains (paper: 0.2, 0.3) and ė low-pass.
        max_linear_m_s, max_angular_rad_s: command limits of the two inputs.
        tol_t_m, tol_r_deg: convergence tolerance on the *estimated* error.
        hold_steps: steps the error must stay inside the tolerance.
        max_steps: give up after this many control steps.
        max_lost: consecutive steps without a trusted pose (no frame, stale frame, lost pose)
            the loop rides out with the robot stopped before giving up.
        max_frame_age_s: a frame older than this on the run's clock is not trusted (None: one
            control period); a frame whose timestamp does not advance never is.
    """

    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    kp: float = 0.2
    kd: float = 0.3
    derivative_alpha: float = 0.3
    max_linear_m_s: float = 0.4
    max_angular_rad_s: float = 1.5
    tol_t_m: float = 0.003
    tol_r_deg: float = 0.5
    hold_steps: int = 3
    max_steps: int = 200
    max_lost: int = 50
    max_frame_age_s: float | None = None

    def __post_init__(self) -> None:
        if self.max_frame_age_s is not None and not self.max_frame_age_s > 0:
            raise ValueError(
                f"max_frame_age_s must be positive or None, got {self.max_frame_age_s}"
            )
        if not (self.kp > 0 and self.kd >= 0 and math.isfinite(self.kp + self.kd)):
            raise ValueError(f"need kp > 0 and kd >= 0, got kp={self.kp}, kd={self.kd}")
        if not 0 <= self.derivative_alpha < 1:
            raise ValueError(f"derivative_alpha must lie in [0, 1), got {self.derivative_alpha}")
        if not (self.max_linear_m_s > 0 and self.max_angular_rad_s > 0):
            raise ValueError("velocity limits must be positive")
        if not (self.tol_t_m > 0 and self.tol_r_deg > 0):
            raise ValueError("tolerances must be positive")
        if self.hold_steps < 1 or self.max_steps < 1 or self.max_lost < 0:
            raise ValueError("hold_steps and max_steps must be >= 1, max_lost >= 0")


@dataclasses.dataclass
class AxisServoResult:
    """Outcome of one 1-DoF servo run.

    Attributes:
        status: "converged", "max_steps", "lost: <reason>" or "aborted: <reason>" (actuator
            or source failed; robot stopped). converged: bool. steps: int.
        dof: "translation" / "rotation". s_start, s_goal: the scalar configuration (m or rad,
            rotation unwrapped from the start). log: per-step arrays s (K,), u (K, 2), error (K,),
            num_inliers (K,), held (K,) (zero commanded, pose not trusted), step_s (K,) compute
            time, and truth (K, ...) where given.
        events: (step, what happened) for every step that was not a plain tracked step.
    """

    status: str
    converged: bool
    steps: int
    dof: str
    s_start: float
    s_goal: float
    log: dict[str, np.ndarray]
    events: list[tuple[int, str]] = dataclasses.field(default_factory=list)


class _ScalarPD:
    """pd_step on one configuration slot (the generic controller with a 1 × 1 M)."""

    _step = staticmethod(jax.jit(pd_step))

    def __init__(self, dof: str, gain: float, dt: float, cfg: AxisServoConfig) -> None:
        d_t = 1 if dof == "translation" else 0
        u_max = cfg.max_linear_m_s if dof == "translation" else cfg.max_angular_rad_s
        self.slot = SLOT_OF_DOF[dof]
        self.col = INPUT_OF_DOF[dof]
        self.params = make_pd_controller(
            jnp.array([[gain]], jnp.float32), dt, d_t=d_t, kp=cfg.kp, kd=cfg.kd,
            derivative_alpha=cfg.derivative_alpha, u_max=u_max, tol_t=cfg.tol_t_m,
            tol_r=math.radians(cfg.tol_r_deg), hold_steps=cfg.hold_steps,
        )  # fmt: skip
        self.state = pd_init(self.params)

    def restart(self) -> None:
        """Forget the derivative history after held steps the controller did not see."""
        self.state = pd_restart(self.state)

    def __call__(self, s: float, s_goal: float) -> tuple[np.ndarray, Any]:
        q = np.zeros(6, np.float32)
        g = np.zeros(6, np.float32)
        q[self.slot], g[self.slot] = s, s_goal
        u6, self.state, info = self._step(self.params, self.state, jnp.asarray(q), jnp.asarray(g))
        u = np.zeros(2)
        v = float(u6[self.slot])
        u[self.col] = v if np.isfinite(v) else 0.0  # never send NaN to an actuator
        return u, info


def scalar_config(ident: Identification, axis: AxisModel, est: PoseEstimate) -> float:
    """The scalar configuration s of a pose (m or rad, rotation in (−π, π]), signed so that a
    positive command increases it: s = sign(gain) · q[slot] (forward / counter-clockwise, as
    the RVR's v and ω), whatever sign the PCA gave the axis. s = 0 at I_0."""
    q = np.asarray(
        _to_config(ident.space, jnp.asarray(est.R, jnp.float32), jnp.asarray(est.t, jnp.float32))
    )
    return float(np.sign(axis.gain) * q[axis.slot])


# One compiled call instead of ~20 eagerly dispatched ops (~ms on a CPU) per control step.
_to_config = jax.jit(lambda space, R, t: space.to_config(R, t))


class AxisServo:
    """Drive to a goal distance along the discovered translation axis, or turn to a goal angle
    about the discovered rotation axis (1-DoF PD through the fitted M; see module docstring).

    Args:
        ident: an RVR identification (``identify_rvr``). dof: which DoF (default: its kind).
        cfg: AxisServoConfig.
    """

    def __init__(
        self, ident: Identification, cfg: AxisServoConfig | None = None, dof: str | None = None
    ) -> None:
        self.ident = ident
        self.cfg = cfg or AxisServoConfig()
        self.axis = AxisModel.from_identification(ident, dof)
        self.tracker = PoseTracker(ident, self.cfg.tracking)

    def measure(self, frame: RGBDFrame) -> float:
        """s of a frame by matching it to I_0 (for goal images); raises when it cannot."""
        est = self.tracker.acquire(frame)
        if est is None:
            raise RuntimeError("the frame could not be matched to the reference image I_0")
        return scalar_config(self.ident, self.axis, est)

    def run(
        self,
        source,
        actuator,
        goal: float,
        *,
        relative: bool = False,
        truth: Callable[[], dict] | None = None,
        on_step: Callable[[int, RGBDFrame, dict], None] | None = None,
        clock: Callable[[], float] | None = None,
        tracker_hook: Callable[[Any], Any] | None = None,
    ) -> AxisServoResult:
        """Servo from where the body is to ``goal`` (m or rad in the signed ``s`` of
        ``scalar_config``: 0 at I_0, positive forward / counter-clockwise; ``relative``: from
        the start).

        A rotation goal is reached by the shortest turn unless ``relative`` (then exactly
        ``goal`` radians, e.g. 2π for a full turn). ``truth()`` is logged, never used.

        Faults are handled as in ``Servo.run``: an untrusted step (no frame, a stale frame,
        no trusted pose after re-acquisition) commands zero and the loop resumes once a
        trusted pose comes back; a failing actuator or source ends the run "aborted: ..." with
        the robot stopped. ``clock`` (the source's clock now) enables the frame-age check;
        ``tracker_hook`` wraps every tracker made.
        """
        cfg, axis = self.cfg, self.axis
        dt = self.ident.dt
        max_age = dt if cfg.max_frame_age_s is None else cfg.max_frame_age_s
        self.tracker.tracker_hook = tracker_hook
        log: dict[str, list] = {k: [] for k in ("s", "u", "error", "num_inliers", "held",
                                                "step_s")}  # fmt: skip
        truths: list[dict] = []
        events: list[tuple[int, str]] = []

        def result(status, converged, k, s_start, s_goal):
            out = _arrays(log)
            if truths:
                out.update(
                    {f"true_{key}": np.asarray([t[key] for t in truths]) for key in truths[0]}
                )
            return AxisServoResult(status, converged, k, axis.dof, s_start, s_goal, out, events)

        try:
            frame = first_frame(source, cfg.max_lost + 1)
        except Exception as e:
            safe_stop(actuator)
            return result(f"aborted: source failed: {describe_error(e)}", False, 0, math.nan,
                          math.nan)  # fmt: skip
        est = self.tracker.acquire(frame)
        if est is None:
            safe_stop(actuator)
            return result("lost: the start image could not be matched to I_0", False, 0,
                          math.nan, math.nan)  # fmt: skip
        raw = scalar_config(self.ident, axis, est)
        s = s_start = raw
        if relative:
            s_goal = s_start + float(goal)
        elif axis.dof == "rotation":
            s_goal = s_start + float(wrap_angle(goal - s_start))
        else:
            s_goal = float(goal)
        pd = _ScalarPD(axis.dof, abs(axis.gain), dt, cfg)
        prev_ts = frame.timestamp
        status, converged, lost, k, trusted = "max_steps", False, 0, 0, True
        try:
            for k in range(1, cfg.max_steps + 1):
                t0 = time.perf_counter()
                if trusted:
                    u, info = pd(s, s_goal)
                else:
                    u, info = np.zeros(2), None
                compute = time.perf_counter() - t0
                frame, why, abort = apply_and_capture(
                    actuator, u, dt, source, prev_ts, clock, max_age
                )
                if abort:
                    status = abort
                    events.append((k, status))
                    break
                t0 = time.perf_counter()
                est = None
                if why is None:
                    prev_ts = frame.timestamp
                    n_acq = self.tracker.acquisitions
                    est = self.tracker.update(frame)
                    if est is None:
                        why = "pose lost, re-acquisition failed"
                    elif self.tracker.acquisitions > n_acq:
                        events.append((k, "re-acquired"))
                if why is None:
                    new = scalar_config(self.ident, axis, est)
                    # Unwrap by the per-step increment (|Δ| < π at any sane rate).
                    s = s + float(wrap_angle(new - raw)) if axis.dof == "rotation" else new
                    raw = new
                    if not trusted:
                        events.append((k, f"resumed after {lost} held steps"))
                        pd.restart()
                    lost = 0
                else:
                    safe_stop(actuator)
                    events.append((k, why))
                    lost += 1
                compute += time.perf_counter() - t0
                rec = {"s": s, "u": u, "error": s_goal - s,
                       "num_inliers": est.num_inliers if est is not None else 0,
                       "held": not trusted, "step_s": compute}  # fmt: skip
                for key, v in rec.items():
                    log[key].append(v)
                if truth is not None:
                    truths.append(truth())
                if why is not None:
                    trusted = False
                    if lost > cfg.max_lost:
                        status = f"lost: pose untrustworthy for {lost} steps (last: {why})"
                        break
                    continue
                if on_step is not None:
                    on_step(k, frame, rec)
                was_trusted, trusted = trusted, True
                if was_trusted and bool(info.done):
                    status, converged = "converged", True
                    break
        finally:
            safe_stop(actuator)
        return result(status, converged, k, s_start, s_goal)


def _arrays(log: dict[str, list]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, np.float64) for k, v in log.items()}


# ---- planar goal by turn–drive–turn -------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PlanarModel:
    """The plane of motion assembled from a translation and a rotation identification.

    Everything is in the camera frame, relative to the translation identification's I_0.

    Attributes:
        normal: (3,) unit rotation axis, signed so that ω > 0 (a left turn) turns positively.
        forward: (3,) unit direction of v > 0 at I_0, orthogonal to ``normal``.
        left: (3,) ``normal × forward``.
        pivot: (3,) the turning point of the body at I_0, metres.
        gain_v: metres per metre of commanded travel (|M| entry of the translation fit).
        gain_w: radians per radian of commanded turn (|M| entry of the rotation fit).
    """

    normal: np.ndarray
    forward: np.ndarray
    left: np.ndarray
    pivot: np.ndarray
    gain_v: float
    gain_w: float

    @staticmethod
    def from_identifications(
        translation: Identification,
        rotation: Identification,
        rotation_ref_pose: tuple[np.ndarray, np.ndarray],
    ) -> PlanarModel:
        """``rotation_ref_pose`` = (R, t) of the rotation identification's I_0 relative to the
        translation one's (``p_rot0 = R p_trans0 + t``; e.g. ``PoseTracker(translation)
        .acquire(rotation.reference)``): it carries the turning point over."""
        at = AxisModel.from_identification(translation, "translation")
        ar = AxisModel.from_identification(rotation, "rotation")
        n = np.asarray(ar.axis) * np.sign(ar.gain)
        n /= np.linalg.norm(n)
        f = np.asarray(at.axis) * np.sign(at.gain)
        f = f - (f @ n) * n
        if np.linalg.norm(f) < 0.5:
            raise ValueError(
                "the translation axis is not in the plane of the rotation (angle to the "
                f"rotation axis {np.degrees(np.arccos(min(1.0, abs(at.axis @ n)))):.1f}°)"
            )
        f /= np.linalg.norm(f)
        R, t = (np.asarray(x, np.float64) for x in rotation_ref_pose)
        pivot_rot = np.asarray(rotation.space.pivot, np.float64)
        pivot = R.T @ (pivot_rot - t)
        return PlanarModel(n, f, np.cross(n, f), pivot, abs(at.gain), abs(ar.gain))

    def state(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Relative pose (R (3, 3), t (3,)) -> (x m, y m, heading rad in (−π, π]): the pivot's
        displacement along forward/left and the turn about the normal."""
        R = np.asarray(R, np.float64)
        c = R @ self.pivot + np.asarray(t, np.float64) - self.pivot
        from scipy.spatial.transform import Rotation

        psi = float(self.normal @ Rotation.from_matrix(R).as_rotvec())
        return np.array([self.forward @ c, self.left @ c, float(wrap_angle(psi))])


@dataclasses.dataclass(frozen=True)
class Segment:
    """One leg of a plan: ``kind`` "turn" (target heading, rad) or "drive" (signed distance
    along the heading at the leg's start, m)."""

    kind: str
    target: float


def plan_turn_drive_turn(
    start: np.ndarray,
    goal: np.ndarray,
    *,
    position_tol_m: float = 0.01,
    allow_reverse: bool = True,
) -> list[Segment]:
    """(x, y, heading) start and goal -> turn to face the goal, drive, turn to the heading.

    With ``allow_reverse`` a goal behind the robot is reached backwards (the first turn is
    then ≤ 90°). A goal within ``position_tol_m`` is a single turn.
    """
    start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    if start.shape != (3,) or goal.shape != (3,):
        raise ValueError(f"start and goal must be (3,) got {start.shape}, {goal.shape}")
    d = goal[:2] - start[:2]
    dist = float(np.hypot(*d))
    plan = []
    if dist > position_tol_m:
        bearing = math.atan2(d[1], d[0])
        sign = 1.0
        if allow_reverse and abs(wrap_angle(bearing - start[2])) > math.pi / 2:
            bearing, sign = bearing + math.pi, -1.0
        plan += [Segment("turn", float(wrap_angle(bearing))), Segment("drive", sign * dist)]
    plan.append(Segment("turn", float(wrap_angle(goal[2]))))
    return plan


@dataclasses.dataclass(frozen=True)
class PlanarServoConfig:
    """Turn–drive–turn settings.

    Attributes:
        axis: the 1-DoF PD of every segment (gains, limits, tolerances, step limit).
        position_tol_m: re-plan while the estimated position error exceeds this.
        max_rounds: turn–drive–turn rounds at most.
        allow_reverse: drive backwards to a goal behind the robot.
    """

    axis: AxisServoConfig = dataclasses.field(default_factory=AxisServoConfig)
    position_tol_m: float = 0.01
    max_rounds: int = 3
    allow_reverse: bool = True


@dataclasses.dataclass
class PlanarServoResult:
    """status ("converged", "max_rounds", "lost: ..."), the segments flown (kind, target,
    status, steps), per-step log state (K, 3) / u (K, 2) / segment (K,), goal and final
    estimated state (x, y, heading)."""

    status: str
    converged: bool
    segments: list[dict]
    goal: np.ndarray
    final: np.ndarray
    log: dict[str, np.ndarray]


class PlanarServo:
    """Servo the RVR to a planar goal through its two discovered 1-DoF spaces."""

    def __init__(
        self,
        translation: Identification,
        rotation: Identification,
        cfg: PlanarServoConfig | None = None,
    ) -> None:
        self.cfg = cfg = cfg or PlanarServoConfig()
        self.ident = translation
        self.tracker = PoseTracker(translation, cfg.axis.tracking)
        rel = self.tracker.acquire(rotation.reference)
        if rel is None:
            raise RuntimeError("the two identifications' reference images could not be matched")
        self.model = PlanarModel.from_identifications(translation, rotation, (rel.R, rel.t))

    def goal_state(self, frame: RGBDFrame) -> np.ndarray:
        """(x, y, heading) of a goal image."""
        est = self.tracker.acquire(frame)
        if est is None:
            raise RuntimeError("the goal image could not be matched to the reference image I_0")
        return self.model.state(est.R, est.t)

    def run(
        self,
        source,
        actuator,
        goal: np.ndarray,
        *,
        truth: Callable[[], dict] | None = None,
        clock: Callable[[], float] | None = None,
        tracker_hook: Callable[[Any], Any] | None = None,
    ) -> PlanarServoResult:
        """From where the body is to ``goal`` (x, y, heading) in the model's plane.
        ``truth()`` is logged after every step, never used for control. Faults are handled
        as in ``AxisServo.run`` (``clock``, ``tracker_hook`` likewise); ``self.events`` lists
        (segment, step, what happened) for the steps that were not plain tracked steps."""
        cfg = self.cfg
        goal = np.asarray(goal, np.float64)
        self._clock = clock
        self.tracker.tracker_hook = tracker_hook
        self.events: list[tuple[int, int, str]] = []
        log: dict[str, list] = {"state": [], "u": [], "segment": [], "held": []}
        truths: list[dict] = []
        segments: list[dict] = []
        try:
            frame = first_frame(source, cfg.axis.max_lost + 1)
        except Exception as e:
            safe_stop(actuator)
            return PlanarServoResult(f"aborted: source failed: {describe_error(e)}", False, [],
                                     goal, np.full(3, np.nan), _arrays(log))  # fmt: skip
        est = self.tracker.acquire(frame)
        if est is None:
            safe_stop(actuator)
            return PlanarServoResult("lost: the start image could not be matched to I_0", False,
                                     [], goal, np.full(3, np.nan), _arrays(log))  # fmt: skip
        self._prev_ts = frame.timestamp
        state = self.model.state(est.R, est.t)
        status, converged = "max_rounds", False
        try:
            for _ in range(cfg.max_rounds):
                plan = plan_turn_drive_turn(state, goal, position_tol_m=cfg.position_tol_m,
                                            allow_reverse=cfg.allow_reverse)  # fmt: skip
                for seg in plan:
                    state, seg_status, steps = self._segment(
                        source, actuator, state, seg, goal, len(segments), log, truths, truth
                    )
                    segments.append({"kind": seg.kind, "target": seg.target,
                                     "status": seg_status, "steps": steps})  # fmt: skip
                    if seg_status.startswith(("lost", "aborted")):
                        status = seg_status
                        break
                if status.startswith(("lost", "aborted")):
                    break
                pos_err = float(np.hypot(*(goal[:2] - state[:2])))
                head_err = abs(float(wrap_angle(goal[2] - state[2])))
                if pos_err <= cfg.position_tol_m and head_err <= math.radians(
                    2 * cfg.axis.tol_r_deg
                ):
                    status, converged = "converged", True
                    break
        finally:
            safe_stop(actuator)
        out = _arrays(log)
        if truths:
            out.update({f"true_{key}": np.asarray([t[key] for t in truths]) for key in truths[0]})
        return PlanarServoResult(status, converged, segments, goal, state, out)

    def _segment(self, source, actuator, state, seg: Segment, goal, index, log, truths, truth):
        """One 1-DoF leg: PD on the heading (turn) or on the distance along the heading at the
        leg's start (drive) -> (final state, status, steps)."""
        cfg, m = self.cfg.axis, self.model
        if seg.kind == "turn":
            pd = _ScalarPD("rotation", m.gain_w, self.ident.dt, cfg)
            s, s_goal = 0.0, float(wrap_angle(seg.target - state[2]))
        else:
            pd = _ScalarPD("translation", m.gain_v, self.ident.dt, cfg)
            heading = np.array([math.cos(state[2]), math.sin(state[2])])
            origin = state[:2].copy()
            # The goal's projection on the current heading (negative = reverse): absorbs the
            # small aim error left by the first turn.
            s, s_goal = 0.0, float(heading @ (goal[:2] - origin))
        dt = self.ident.dt
        max_age = dt if cfg.max_frame_age_s is None else cfg.max_frame_age_s
        lost, k, trusted = 0, 0, True
        for k in range(1, cfg.max_steps + 1):
            if trusted:
                u, info = pd(s, s_goal)
                if bool(info.done):
                    return state, "converged", k
            else:
                u = np.zeros(2)
            frame, why, abort = apply_and_capture(
                actuator, u, dt, source, self._prev_ts, self._clock, max_age
            )
            if abort:
                return state, abort, k
            est = None
            if why is None:
                self._prev_ts = frame.timestamp
                est = self.tracker.update(frame)
                if est is None:
                    why = "pose lost, re-acquisition failed"
            log["held"].append(not trusted)
            log["segment"].append(index)
            log["u"].append(u)
            if truth is not None:
                truths.append(truth())
            if why is not None:
                safe_stop(actuator)
                self.events.append((index, k, why))
                log["state"].append(state)
                lost += 1
                trusted = False
                if lost > cfg.max_lost:
                    return state, f"lost: pose untrustworthy for {lost} steps (last: {why})", k
                continue
            if not trusted:
                self.events.append((index, k, f"resumed after {lost} held steps"))
                pd.restart()
            lost, trusted = 0, True
            new = m.state(est.R, est.t)
            if seg.kind == "turn":
                s += float(wrap_angle(new[2] - state[2]))
            else:
                s = float(heading @ (new[:2] - origin))
            state = new
            log["state"].append(state)
        return state, "max_steps", k


# ---- safety and e-stop (for the run script) -----------------------------------------------


class SafetyStop(RuntimeError):
    """The run was stopped by a safety limit or the e-stop; ``reason`` says which."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class EStop:
    """An e-stop flag, set by ``trigger`` or by a key on a text stream (a daemon thread).

    ``listen(stream)`` reads characters; 'q', 'Q' or a space trigger the stop. On a terminal
    the caller should put it in cbreak mode so a single key arrives without Enter.
    """

    KEYS = frozenset("qQ ")

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def trigger(self, reason: str = "e-stop") -> None:
        if not self._event.is_set():
            self.reason = reason
            self._event.set()

    @property
    def triggered(self) -> bool:
        return self._event.is_set()

    def listen(self, stream) -> threading.Thread:
        def run():
            try:
                while not self._event.is_set():
                    ch = stream.read(1)
                    if not ch:  # EOF: nobody can press a key any more; keep running
                        return
                    if ch in self.KEYS:
                        self.trigger(f"e-stop key {ch!r}")
                        return
            except (OSError, ValueError):  # stream closed under us
                return

        th = threading.Thread(target=run, name="estop", daemon=True)
        th.start()
        return th


class SafeActuator:
    """An Actuator with the run's safety layer in front of it.

    Every ``apply`` checks the e-stop and the elapsed time, clips the command to the velocity
    caps (with a RuntimeWarning) and, after applying, asks ``workspace()`` (if given) whether
    the robot is still inside its workspace. A violated check stops the robot and raises
    SafetyStop. The wrapped actuator's own limits and watchdog stay in force behind this.

    Args:
        actuator: the robot (RVRDriver, RVRTwin, ...).
        max_linear_m_s, max_angular_rad_s: caps on |v| and |ω|.
        max_duration_s: wall-clock (or simulated, via ``clock``) limit from the first command.
        workspace: () -> str | None, a reason when the robot has left its workspace.
        estop: EStop flag.
        clock: () -> seconds (default time.monotonic; the twin passes its simulated clock).
    """

    def __init__(
        self,
        actuator,
        *,
        max_linear_m_s: float,
        max_angular_rad_s: float,
        max_duration_s: float = 120.0,
        workspace: Callable[[], str | None] | None = None,
        estop: EStop | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        for name, val in (("max_linear_m_s", max_linear_m_s),
                          ("max_angular_rad_s", max_angular_rad_s),
                          ("max_duration_s", max_duration_s)):  # fmt: skip
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive and finite, got {val}")
        self.actuator = actuator
        self.max_linear_m_s = float(max_linear_m_s)
        self.max_angular_rad_s = float(max_angular_rad_s)
        self.max_duration_s = float(max_duration_s)
        self.workspace = workspace
        self.estop = estop or EStop()
        self.clock = clock or time.monotonic
        self._t0: float | None = None
        self.clipped = 0

    @property
    def num_inputs(self) -> int:
        return 2

    def _fail(self, reason: str):
        self.stop()
        raise SafetyStop(reason)

    def apply(self, u: np.ndarray, dt: float) -> None:
        if self.estop.triggered:
            self._fail(self.estop.reason or "e-stop")
        now = self.clock()
        if self._t0 is None:
            self._t0 = now
        if now - self._t0 > self.max_duration_s:
            self._fail(f"maximum run duration {self.max_duration_s:g} s reached")
        u = np.asarray(u, np.float64).reshape(-1)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            self._fail(f"refusing command {u.tolist()}: need a finite (2,) [v, ω]")
        lim = np.array([self.max_linear_m_s, self.max_angular_rad_s])
        uc = np.clip(u, -lim, lim)
        if np.any(uc != u):
            self.clipped += 1
            warnings.warn(f"command {u.tolist()} clipped to {uc.tolist()}", RuntimeWarning,
                          stacklevel=2)  # fmt: skip
        self.actuator.apply(uc, dt)
        if self.workspace is not None:
            why = self.workspace()
            if why:
                self._fail(f"workspace: {why}")

    def stop(self) -> None:
        self.actuator.stop()


# ---- recordings of sequences --------------------------------------------------------------


def load_sequence(path: str | Path) -> tuple[list[RGBDFrame], np.ndarray, dict]:
    """A recording folder -> (frames I_0..I_T, commands (T, 2), manifest meta).

    The commands are the recorded ``apply`` lines; a recording of a sequence holds one command
    between consecutive frames (I_0 first), so T = frames − 1 is checked.
    """
    from kpservo.hardware.replay import RecordingError, ReplaySource

    src = ReplaySource(path)
    frames = [src.frame(i) for i in range(len(src))]
    cmds = [c["u"] for c in src.commands if c.get("kind", "apply") == "apply"]
    commands = np.asarray(cmds, np.float64).reshape(-1, 2)
    if len(frames) < 2:
        raise RecordingError(f"{path}: a sequence needs at least 2 frames, has {len(frames)}")
    if commands.shape[0] != len(frames) - 1:
        # A killed run may hold a command whose frame never landed: keep the ones that have one.
        if commands.shape[0] == len(frames):
            commands = commands[:-1]
        else:
            raise RecordingError(
                f"{path}: {len(frames)} frames but {commands.shape[0]} commands (need frames − 1)"
            )
    return frames, commands, dict(src.manifest.get("meta", {}))


def record_sequence(
    source,
    actuator,
    commands: np.ndarray,
    dt: float,
    path: str | Path,
    *,
    meta: dict | None = None,
    after_frame: Callable[[int], dict | None] | None = None,
    fsync: bool = True,
) -> list[RGBDFrame]:
    """Record an excitation (I_0, then apply + capture per command) into a recording folder.

    ``after_frame(k)`` may return per-frame extras (e.g. the twin's true pose) collected into
    the manifest's ``meta["per_frame"]``. The recording is closed (complete) on return and on
    any exception (``ended_by`` names it).
    """
    from kpservo.hardware.recording import Recorder, RecordingActuator, RecordingSource

    rec = Recorder(path, source.intrinsics, meta=dict(meta or {}, dt_s=float(dt)), fsync=fsync)
    extras: list[dict] = []
    src = RecordingSource(source, rec)
    act = RecordingActuator(actuator, rec)

    def on_frame(frame, u):
        if after_frame is not None:
            e = after_frame(len(extras))
            extras.append(e or {})

    ended = None
    try:
        frames = record_excitation(src, act, commands, dt, on_frame=on_frame)
    except BaseException as e:
        ended = type(e).__name__
        raise
    finally:
        final = {"per_frame": extras} if after_frame is not None else {}
        if ended is not None:
            final["ended_by"] = ended
        rec.close(**final)
    return frames


# ---- analysis of one sequence (Tables I–II, Figs. 6–7) ------------------------------------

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

    depth: DepthSamplingConfig = dataclasses.field(default_factory=DepthSamplingConfig)
    estimator: PoseEstimatorConfig = dataclasses.field(default_factory=PoseEstimatorConfig)
    min_displacement_px: float = 10.0
    max_seeds: int = 1000
    tracker: str = "lk"
    num_refs: int = 12
    xfeat_top_k: int = 1024
    mask_dilate_px: int = 8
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
    from scipy.spatial.transform import Rotation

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
    est = PoseEstimator(cfg.estimator, intr.as_array(), seed=cfg.seed)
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
        q = frame_quality(_PoseNP(e.R, e.t), e.inliers, P[0], uv[k], intr)
        n_in[k], r_in[k] = q.num_inliers, q.residual_px
        if k and e.inliers.any():
            r = reprojection_residual_px(_PoseNP(e.R, e.t), P[0][e.inliers], uv[k][e.inliers],
                                         intr)  # fmt: skip
            kp_res_sum[e.inliers] += r
            kp_res_n[e.inliers] += 1
    kp_res = np.where(kp_res_n > 0, kp_res_sum / np.maximum(kp_res_n, 1), np.nan)
    inl0 = valid[0] & np.any(np.stack([e.inliers for e in ests[1:]]), axis=0)
    c = P[0][inl0].astype(np.float64).mean(axis=0) if inl0.any() else np.zeros(3)
    trans = np.einsum("kij,j->ki", R, c) + t - c
    rotvec = Rotation.from_matrix(R).as_rotvec()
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
            inc = Rotation.from_matrix(R[k] @ prev.T).as_rotvec()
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


@dataclasses.dataclass(frozen=True)
class _PoseNP:
    R: np.ndarray
    t: np.ndarray


# ---- simulated sequences on the twin ------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SimSequencesConfig:
    """The twin's sequences for ``source=sim``.

    Attributes:
        per_kind: sequences of each kind (paper: 5).
        seed: draws of start poses and noise streams.
        translation_steps, rotation_steps: T (paper: 16 and 36).
        linear_m_s, turns: see ExcitationConfig.
        heading_spread_deg: start headings of translation sequences drawn within ±this.
        position_spread_m: start positions drawn within ±this of the centred start.
        velocity_noise_rel: the twin's multiplicative command noise.
        width, height: image size, pixels.
    """

    per_kind: int = 5
    seed: int = 0
    translation_steps: int = 16
    rotation_steps: int = 36
    linear_m_s: float = 0.3
    turns: float = 1.05
    heading_spread_deg: float = 15.0
    position_spread_m: float = 0.05
    velocity_noise_rel: float = 0.02
    width: int = 640
    height: int = 400


def make_sim_sequences(out_dir: str | Path, cfg: SimSequencesConfig | None = None) -> list[Path]:
    """Record ``per_kind`` translation and rotation sequences of the twin into
    ``out_dir/{translation,rotation}_NN`` (kpservo recordings; meta holds the true poses)."""
    from kpservo.sim.rvr import RVRTwin, RVRTwinConfig

    cfg = cfg or SimSequencesConfig()
    out_dir = Path(out_dir)
    rng = np.random.default_rng([int(cfg.seed), 0x5EC])
    twin_cfg = RVRTwinConfig(seed=cfg.seed, width=cfg.width, height=cfg.height,
                             velocity_noise_rel=cfg.velocity_noise_rel)  # fmt: skip
    paths = []
    with RVRTwin(twin_cfg) as twin:
        dt = twin_cfg.dt_s
        for kind in KINDS:
            exc = ExcitationConfig(
                kind=kind, dt_s=dt, linear_m_s=cfg.linear_m_s, turns=cfg.turns,
                steps=cfg.translation_steps if kind == "translation" else cfg.rotation_steps,
            )  # fmt: skip
            u = exc.commands()
            for i in range(cfg.per_kind):
                th = math.radians(rng.uniform(-1, 1) * cfg.heading_spread_deg)
                if kind == "rotation":
                    th = rng.uniform(-math.pi, math.pi)
                centre = rng.uniform(-1, 1, 2) * cfg.position_spread_m
                half = 0.5 * exc.num_steps * dt * cfg.linear_m_s if kind == "translation" else 0
                start = np.array([centre[0] - half * math.cos(th),
                                  centre[1] - half * math.sin(th), th])  # fmt: skip
                twin.reset(pose_2d=start, seed=int(rng.integers(1 << 31)))
                path = out_dir / f"{kind}_{i:02d}"
                meta = {"kind": kind, "source": "sim", "robot": "sim", "camera": "sim",
                        "mode": f"record-{kind}", "command": u[0].tolist(),
                        "sim_start_pose_2d": start.tolist()}  # fmt: skip
                record_sequence(
                    twin,
                    twin,
                    u,
                    dt,
                    path,
                    meta=meta,
                    fsync=False,
                    after_frame=lambda k: {"pose_2d": twin.pose_2d.tolist()},
                )
                paths.append(path)
    return paths
