"""Deployment stage (paper Section II-B): goal and start by re-identification, then a PD loop
in the identified configuration space while tracking keypoints.

Each step: control → apply → capture → track S' → RANSAC-KU against P_0 → q → convergence.
When a step cannot be trusted (no frame in time, a stale frame, RANSAC ``ok=False``, a pose far
from the prediction) the loop commands zero and re-acquires S' by matching against I_0 instead
of driving blind; if the pose stays untrusted it stops the actuator and reports why (see
``Servo.run`` and docs/architecture.md, "Faults").
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.control.pd import make_pd_controller, pd_init, pd_restart, pd_step
from kpservo.pipeline.estimate import PoseEstimate, PoseEstimator, PoseEstimatorConfig
from kpservo.pipeline.identification import DepthSamplingConfig, Identification
from kpservo.pipeline.protocols import Actuator, RGBDSource
from kpservo.vision.camera import RGBDFrame, frame_points
from kpservo.vision.matchers import make_matcher
from kpservo.vision.trackers import make_tracker
from kpservo.vision.trackers.anchored import AnchoredLKTracker
from kpservo.vision.trackers.protocol import Tracker


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Decoupled PD in configuration space, u = M⁻¹(Kp e + Kd ė)/dt (per-step gains).

    Attributes:
        kp, kd: per-step gains on every configuration entry (paper: 0.2 and 0.3).
        derivative_alpha: low-pass coefficient of ė in [0, 1) (0 = raw difference).
        u_max: per-actuator limit (absolute, actuator units) or None for none.
        tol_t_m, tol_r_deg: convergence tolerances on the *estimated* error.
        hold_steps: the error must stay inside the tolerances this many steps.
        max_steps: give up after this many control steps.
        run_forever: stabilisation mode: never stop on convergence (until max_steps).
    """

    kp: float = 0.2
    kd: float = 0.3
    derivative_alpha: float = 0.5
    u_max: tuple[float, ...] | None = None
    tol_t_m: float = 0.003
    tol_r_deg: float = 0.5
    hold_steps: int = 5
    max_steps: int = 300
    run_forever: bool = False

    def __post_init__(self) -> None:
        if not (self.kp >= 0 and self.kd >= 0):  # "not >=" also refuses NaN
            raise ValueError(f"gains must be non-negative, got kp={self.kp}, kd={self.kd}")
        if self.kp == 0:
            raise ValueError("kp must be positive: with kp = 0 the loop never moves")
        if not (math.isfinite(self.kp) and math.isfinite(self.kd)):
            raise ValueError(f"gains must be finite, got kp={self.kp}, kd={self.kd}")
        if not 0 <= self.derivative_alpha < 1:
            raise ValueError(f"derivative_alpha must lie in [0, 1), got {self.derivative_alpha}")
        if self.u_max is not None and any(not (v > 0 and math.isfinite(v)) for v in self.u_max):
            raise ValueError(f"u_max entries must be positive, got {self.u_max}")
        if not (self.tol_t_m > 0 and self.tol_r_deg > 0):
            raise ValueError("tolerances must be positive")
        if self.hold_steps < 1 or self.max_steps < 1:
            raise ValueError("hold_steps and max_steps must be >= 1")


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    """Settings of the servo stage.

    Attributes:
        matcher: re-identification matcher for goal, start and re-acquisition ("sift", ...).
        tracker: temporal tracker inside the loop ("lk").
        depth: depth sampling at keypoints.
        estimator: RANSAC-KU settings.
        controller: PD settings.
        q_filter_alpha: exponential smoothing of the measured q in [0, 1) (0 = off).
        dense_acquisition: re-find the identification's dense keypoints when matching goal,
            start and re-acquisition frames (see ``Servo.acquire``); False = sparse matches only.
        dense_min_inliers: fewest RANSAC inliers for a dense acquisition to be used.
        max_reacquire: consecutive untrustworthy steps (no frame, stale frame, lost pose,
            failed re-acquisition) the loop rides out with the robot stopped before it gives
            up (default 50: five seconds at 10 Hz).
        max_frame_age_s: a frame older than this on the source clock (``run(clock=...)``) is
            not trusted; None = one control period. A frame whose timestamp does not advance
            (a repeated buffer) is never trusted.
        max_innovation_t_m, max_innovation_r_deg: a tracked pose further than this from the
            prediction (last trusted q plus the commanded step M u dt) is not trusted (a
            tracker gone wrong can still give RANSAC a consistent set); None = no check.
        seed: base of the RANSAC keys.
    """

    matcher: str = "sift"
    tracker: str = "lk_anchored"
    depth: DepthSamplingConfig = dataclasses.field(default_factory=DepthSamplingConfig)
    estimator: PoseEstimatorConfig = dataclasses.field(default_factory=PoseEstimatorConfig)
    controller: ControllerConfig = dataclasses.field(default_factory=ControllerConfig)
    q_filter_alpha: float = 0.0
    dense_acquisition: bool = True
    dense_min_inliers: int = 30
    max_reacquire: int = 50
    max_frame_age_s: float | None = None
    max_innovation_t_m: float | None = 0.02
    max_innovation_r_deg: float | None = 5.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.q_filter_alpha < 1:
            raise ValueError(f"q_filter_alpha must lie in [0, 1), got {self.q_filter_alpha}")
        if self.max_reacquire < 0:
            raise ValueError("max_reacquire must be >= 0")
        for name in ("max_frame_age_s", "max_innovation_t_m", "max_innovation_r_deg"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be positive or None, got {v}")
        if self.dense_min_inliers < 3:
            raise ValueError(f"dense_min_inliers must be >= 3, got {self.dense_min_inliers}")


@dataclasses.dataclass
class Acquisition:
    """Correspondences between I_0 and a frame, after RANSAC (the set S').

    Attributes:
        uv: (N', 2) pixels in the frame. P0: (N', 3) the same points in I_0, metres.
        ref_uv: (N', 2) their pixels in I_0 (trackers anchor to I_0 through them).
        estimate: the pose of the frame relative to I_0. q: (6,) its configuration.
        num_matches: feature matches before RANSAC.
        dense: True when the identification's dense keypoints were re-found (see
            ``Servo.acquire``), False for the matcher's sparse correspondences.
    """

    uv: np.ndarray
    P0: np.ndarray
    ref_uv: np.ndarray
    estimate: PoseEstimate
    q: np.ndarray
    num_matches: int
    dense: bool = False


@dataclasses.dataclass
class ServoResult:
    """Outcome and per-step log of one servo run.

    Attributes:
        status: "converged", "max_steps", "lost: <reason>" (the pose stayed untrustworthy
            longer than ``max_reacquire`` steps) or "aborted: <reason>" (the actuator or the
            source failed; the robot was stopped).
        converged: bool. steps: control steps taken.
        q_goal: (6,) goal configuration. q_start: (6,).
        log: per-step arrays: q (K, 6), u (K, m), error_t_m (K,), error_r_deg (K,),
            num_inliers (K,), pose_ok (K,), reacquired (K,), held (K,) (True where the step
            commanded zero because the pose was not trusted), step_s (K,) compute time per
            step, and, where a truth callback was given, true_error_t_m / true_error_r_deg (K,).
        events: (step, what happened) for every step that was not a plain tracked step:
            "no frame", "stale frame", "pose not ok", "innovation ...", "re-acquired", ...
    """

    status: str
    converged: bool
    steps: int
    q_goal: np.ndarray
    q_start: np.ndarray
    log: dict[str, np.ndarray]
    events: list[tuple[int, str]] = dataclasses.field(default_factory=list)


class ConfigController:
    """The PD law on the identified space, mapped to actuator commands (square M only)."""

    def __init__(self, ident: Identification, cfg: ControllerConfig) -> None:
        d_t, d_r = ident.dims
        d = d_t + d_r
        M = np.asarray(ident.M)
        if M.shape[0] != d:
            raise ValueError(f"M has {M.shape[0]} rows but the space has d = {d}")
        if M.shape != (d, d):
            raise ValueError(
                f"the decoupled PD needs a square input map (d = m); got M {M.shape}. "
                "Underactuated bodies (e.g. the RVR+) need a planner on top of the discovered space"
            )
        self.space = ident.space
        self.num_inputs = d
        u_max6 = np.inf
        if cfg.u_max is not None:
            if len(cfg.u_max) != d:
                raise ValueError(f"u_max needs {d} entries, got {len(cfg.u_max)}")
            # actuator limits in the active slots of the (6,) layout (pd_step zeroes the others)
            u_max6 = np.full(6, np.inf, np.float32)
            u_max6[np.asarray(ident.space.mask)] = cfg.u_max
        self.params = make_pd_controller(
            jnp.asarray(M, jnp.float32), ident.dt, d_t=d_t, kp=cfg.kp, kd=cfg.kd,
            derivative_alpha=cfg.derivative_alpha, u_max=u_max6, tol_t=cfg.tol_t_m,
            tol_r=np.radians(cfg.tol_r_deg), hold_steps=cfg.hold_steps, run_forever=cfg.run_forever,
        )  # fmt: skip
        self.state = pd_init(self.params)
        self._step = jax.jit(pd_step)
        self._M = M.astype(np.float64)
        self._mask = np.asarray(ident.space.mask)

    def restart(self) -> None:
        """Forget the derivative history after steps the controller did not see."""
        self.state = pd_restart(self.state)

    def predicted_step(self, u: np.ndarray, dt: float) -> np.ndarray:
        """(6,) configuration change that command ``u`` held for ``dt`` should cause (M u dt)."""
        dq = np.zeros(6)
        dq[self._mask] = self._M @ np.asarray(u, np.float64) * dt
        return dq

    def __call__(self, q: np.ndarray, q_goal: np.ndarray):
        u6, self.state, info = self._step(
            self.params, self.state, jnp.asarray(q, jnp.float32), jnp.asarray(q_goal, jnp.float32)
        )
        u = np.asarray(self.space.trim(u6), np.float64)
        if not np.all(np.isfinite(u)):  # never send NaN to an actuator
            u = np.zeros_like(u)
        return u, info


class Servo:
    """The deployment stage on an RGB-D source and an actuator."""

    def __init__(self, ident: Identification, cfg: ServoConfig | None = None) -> None:
        self.ident = ident
        self.cfg = cfg = cfg or ServoConfig()
        self.matcher = make_matcher(cfg.matcher)
        self.estimator = PoseEstimator(
            cfg.estimator, ident.reference.intrinsics.as_array(), seed=cfg.seed
        )
        self._ref_features = self.matcher.detect(ident.reference.rgb, ident.body_mask)
        self._ref_depth_kw = cfg.depth.kwargs()

    # ---- re-identification ------------------------------------------------------------------

    def acquire(self, frame: RGBDFrame) -> Acquisition | None:
        """Re-identify the body in ``frame`` against I_0 -> S' with its I_0 points, or None.

        Matches features of I_0 (inside the body mask) with the frame, then, where a homography
        explains the matches (a planar or nearly planar visible face), re-finds the
        identification's own dense keypoints: I_0 is warped by that homography and every
        keypoint is aligned against it by LK (``AnchoredLKTracker.refine_against_reference``).
        That gives hundreds of sub-pixel correspondences with the well-averaged P_0 of the
        identification instead of tens of detector keypoints (whose localisation limits q* and
        q'_1 to about a degree). Falls back to the sparse matches when that fails.
        """
        feats = self.matcher.detect(frame.rgb, None)
        matches = self.matcher.match_features(self._ref_features, feats)
        if len(matches) < 3:
            return None
        dense = self._acquire_dense(frame, matches) if self.cfg.dense_acquisition else None
        if dense is not None:
            return dense
        P0, v0 = frame_points(self.ident.reference, matches.kpts0, **self._ref_depth_kw)
        P1, v1 = frame_points(frame, matches.kpts1, **self._ref_depth_kw)
        est = self.estimator(P0, P1, v0 & v1)
        if not est.ok:
            return None
        keep = est.inliers
        return Acquisition(
            matches.kpts1[keep], P0[keep], matches.kpts0[keep], est, self.config_of(est),
            len(matches),
        )  # fmt: skip

    def _acquire_dense(self, frame: RGBDFrame, matches) -> Acquisition | None:
        import cv2

        ident = self.ident
        if len(matches) < 8 or ident.uv0.shape[0] < 8:
            return None
        H, inl = cv2.findHomography(
            matches.kpts0.astype(np.float64), matches.kpts1.astype(np.float64), cv2.RANSAC, 3.0
        )
        if H is None or int(inl.sum()) < 8:
            return None
        ok0 = ident.valid0
        ref_uv, P0 = ident.uv0[ok0], ident.P0[ok0]
        aligner = AnchoredLKTracker(anchor_max_move_px=8.0)
        aligner.reset(ident.reference.rgb, ref_uv)
        uv, found = aligner.refine_against_reference(H, frame.rgb)
        if found.sum() < 8:
            return None
        # once more, from the homography of the aligned points, with the usual tight gate
        H2, _ = cv2.findHomography(
            ref_uv[found].astype(np.float64), uv[found].astype(np.float64), cv2.RANSAC, 1.0
        )
        if H2 is not None:
            aligner.anchor_max_move = 2.0
            uv, found = aligner.refine_against_reference(H2, frame.rgb)
        P1, v1 = frame_points(frame, uv, **self._ref_depth_kw)
        est = self.estimator(P0, P1, v1 & found)
        if not est.ok or est.num_inliers < max(8, self.cfg.dense_min_inliers):
            return None
        keep = est.inliers
        return Acquisition(uv[keep], P0[keep], ref_uv[keep], est, self.config_of(est),
                           len(matches), dense=True)  # fmt: skip

    def config_of(self, est: PoseEstimate) -> np.ndarray:
        return np.asarray(
            self.ident.space.to_config(
                jnp.asarray(est.R, jnp.float32), jnp.asarray(est.t, jnp.float32)
            )
        )

    def goal_config(self, goal: RGBDFrame) -> np.ndarray:
        """q* from a goal image; raises when it cannot be matched to I_0."""
        acq = self.acquire(goal)
        if acq is None:
            raise RuntimeError("goal image could not be matched to the reference image I_0")
        return acq.q

    # ---- the loop -------------------------------------------------------------------------

    def run(
        self,
        source: RGBDSource,
        actuator: Actuator,
        q_goal: np.ndarray,
        *,
        truth: Callable[[], tuple[float, float]] | None = None,
        progress: Callable[[int, int], None] | None = None,
        on_step: Callable[[int, RGBDFrame, dict], None] | None = None,
        clock: Callable[[], float] | None = None,
        tracker_hook: Callable[[Tracker], Tracker] | None = None,
    ) -> ServoResult:
        """Servo from wherever the body is now to ``q_goal``.

        Every step is control → apply → capture → track → RANSAC-KU → checks. A step whose
        pose cannot be trusted (no frame in time, a stale or repeated frame, RANSAC
        ``ok=False``, a pose too far from the prediction) commands zero; on the next fresh
        frame the loop tries its tracks, then re-acquires by matching against I_0, and resumes
        where either gives a trusted pose. After ``max_reacquire`` untrusted steps in a row it
        gives up ("lost: ..."). If the actuator or the source raises, the robot is stopped and
        the run ends "aborted: ..." with its log; Ctrl-C stops the robot and propagates.

        Args:
            truth: optional callback -> (true translation error m, rotation error deg) now;
                logged only, never used for control.
            on_step: called after every step with (k, frame or None, record) for logging.
            clock: () -> now on the source's clock, for the frame-age check (the sim's
                ``world.time``; ``time.monotonic`` for a live camera). None: only repeated
                timestamps are caught.
            tracker_hook: wraps every tracker the loop makes (fault injection, logging).
        """
        cfg = self.cfg
        ctl = ConfigController(self.ident, cfg.controller)
        dt = self.ident.dt
        max_age = dt if cfg.max_frame_age_s is None else cfg.max_frame_age_s

        def new_tracker():
            t = make_tracker(cfg.tracker)
            return tracker_hook(t) if tracker_hook is not None else t

        log: dict[str, list] = {k: [] for k in (
            "q", "u", "error_t_m", "error_r_deg", "num_inliers", "pose_ok", "reacquired",
            "held", "step_s", "true_error_t_m", "true_error_r_deg",
        )}  # fmt: skip
        events: list[tuple[int, str]] = []
        q_goal = np.asarray(q_goal, np.float64)
        if q_goal.shape != (6,) or not np.all(np.isfinite(q_goal)):
            raise ValueError(f"q_goal must be a finite (6,) configuration, got {q_goal!r}")

        def result(status, converged, k, q_start):
            arrays = {key: np.asarray(v, np.float64) for key, v in log.items()}
            return ServoResult(status, converged, k, q_goal, q_start, arrays, events)

        try:
            frame = first_frame(source, cfg.max_reacquire + 1)
        except Exception as e:
            safe_stop(actuator)
            why = f"aborted: source failed: {describe_error(e)}"
            return result(why, False, 0, np.full(6, np.nan))
        acq = self.acquire(frame)
        if acq is None:
            safe_stop(actuator)
            return result("lost: start image could not be matched to I_0", False, 0,
                          np.full(6, np.nan))  # fmt: skip
        tracker = new_tracker()
        self._start_tracker(tracker, frame, acq)
        P0 = acq.P0
        q = acq.q.copy()
        q_start = q.copy()
        q_expect = q.copy()  # where the commands since the last trusted pose should have put q
        prev_ts = frame.timestamp
        failures = 0
        trusted = True  # q is the pose of the body now; False: the robot is held at zero
        status = "max_steps"
        converged = False
        info = None
        k = 0
        try:
            for k in range(1, cfg.controller.max_steps + 1):
                t_step = time.perf_counter()
                if trusted:
                    u, info = ctl(q, q_goal)
                else:
                    u = np.zeros(ctl.num_inputs)
                t_cap = time.perf_counter()
                frame, why, abort = apply_and_capture(
                    actuator, u, dt, source, prev_ts, clock, max_age
                )
                if abort:
                    status = abort
                    events.append((k, status))
                    break
                q_expect = q_expect + ctl.predicted_step(u, dt)
                t_cap = time.perf_counter() - t_cap
                est, q_new, reacquired = None, None, False
                if why is None:
                    prev_ts = frame.timestamp
                    uv, vis = tracker.step(frame.rgb)
                    P, valid = frame_points(frame, uv, **self._ref_depth_kw)
                    est = self.estimator(P0, P, valid & vis)
                    if not est.ok:
                        why = "pose not ok"
                    else:
                        q_new = self.config_of(est)
                        why = self._innovation(q_new, q_expect)
                    if why is not None:  # tracks gone bad: re-identify against I_0
                        acq = self.acquire(frame)
                        if acq is not None:
                            tracker = new_tracker()
                            self._start_tracker(tracker, frame, acq)
                            P0, est, q_new, reacquired = acq.P0, acq.estimate, acq.q, True
                            events.append((k, f"{why}: re-acquired"))
                            why = None
                if why is not None:
                    safe_stop(actuator)
                    events.append((k, why))
                    failures += 1
                    self._record(log, q, u, info, est, False, not trusted, t_step, t_cap, truth)
                    trusted = False
                    if failures > cfg.max_reacquire:
                        status = (f"lost: pose untrustworthy for {failures} steps "
                                  f"(last: {why})")  # fmt: skip
                        break
                    continue
                if not trusted:
                    events.append((k, f"resumed after {failures} held steps"))
                    ctl.restart()
                failures = 0
                a = cfg.q_filter_alpha
                q = a * q + (1 - a) * q_new if (a > 0 and trusted) else q_new
                q_expect = q.copy()
                was_trusted, trusted = trusted, True
                self._record(log, q, u, info, est, reacquired, not was_trusted, t_step, t_cap,
                             truth)  # fmt: skip
                if on_step:
                    on_step(k, frame, {key: v[-1] for key, v in log.items() if v})
                if progress:
                    progress(k, cfg.controller.max_steps)
                if was_trusted and bool(info.done):
                    status, converged = "converged", True
                    break
        finally:
            safe_stop(actuator)
        return result(status, converged, k, q_start)

    def _innovation(self, q_new: np.ndarray, q_pred: np.ndarray) -> str | None:
        """None if the tracked q agrees with the prediction, else why not."""
        cfg = self.cfg
        d = q_new - q_pred
        dt_m, dr = float(np.linalg.norm(d[:3])), float(np.degrees(np.linalg.norm(d[3:])))
        if not np.all(np.isfinite(q_new)):
            return "non-finite pose"
        if cfg.max_innovation_t_m is not None and dt_m > cfg.max_innovation_t_m:
            return f"innovation {dt_m * 1e3:.0f} mm"
        if cfg.max_innovation_r_deg is not None and dr > cfg.max_innovation_r_deg:
            return f"innovation {dr:.1f} deg"
        return None

    def _start_tracker(self, tracker, frame: RGBDFrame, acq: Acquisition) -> None:
        """Anchor the tracker to I_0 where it can (no drift over the run), else to ``frame``."""
        if hasattr(tracker, "reset_anchored"):
            visible = np.ones(acq.uv.shape[0], bool)
            tracker.reset_anchored(self.ident.reference.rgb, acq.ref_uv, frame.rgb, acq.uv, visible)
        else:
            tracker.reset(frame.rgb, acq.uv)

    @staticmethod
    def _record(log, q, u, info, est, reacquired, held, t_step, t_cap, truth) -> None:
        log["q"].append(np.asarray(q, np.float64))
        log["u"].append(np.asarray(u, np.float64))
        log["error_t_m"].append(float(info.error_t) if info is not None else np.nan)
        log["error_r_deg"].append(float(np.degrees(info.error_r)) if info is not None else np.nan)
        log["num_inliers"].append(est.num_inliers if est is not None else 0)
        log["pose_ok"].append(bool(est.ok) if est is not None else False)
        log["reacquired"].append(reacquired)
        log["held"].append(held)
        # compute time of the step, without the actuator/capture (rendering in the sim)
        log["step_s"].append(time.perf_counter() - t_step - t_cap)
        if truth is not None:
            et, er = truth()
            log["true_error_t_m"].append(et)
            log["true_error_r_deg"].append(er)


def describe_error(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def apply_and_capture(
    actuator: Actuator,
    u: np.ndarray,
    dt: float,
    source: RGBDSource,
    prev_ts: float,
    clock: Callable[[], float] | None,
    max_age_s: float,
) -> tuple[RGBDFrame | None, str | None, str | None]:
    """One step's I/O for the servo loops -> (frame, why it is untrusted, abort status).

    ``apply(u, dt)`` then ``capture()``. A ``TimeoutError`` from the source (``SourceTimeout``)
    is a missed frame: (None, "no frame ...", None). A frame that is stale (see
    ``stale_reason``) comes back with the reason. Any other exception of either device ends the
    run: (None, None, "aborted: ... failed: ..."); ``KeyboardInterrupt`` propagates.
    """
    try:
        actuator.apply(u, dt)
    except Exception as e:
        return None, None, f"aborted: actuator failed: {describe_error(e)}"
    try:
        frame = source.capture()
    except TimeoutError as e:
        return None, f"no frame ({e})", None
    except Exception as e:
        return None, None, f"aborted: source failed: {describe_error(e)}"
    return frame, stale_reason(frame, prev_ts, clock, max_age_s), None


def first_frame(source: RGBDSource, attempts: int) -> RGBDFrame:
    """The start frame of a run: a missed frame (``TimeoutError``) is tried again, up to
    ``attempts`` captures in all; the last timeout, or any other error, propagates."""
    for i in range(max(1, attempts)):
        try:
            return source.capture()
        except TimeoutError:
            if i + 1 >= attempts:
                raise
    raise AssertionError("unreachable")


def stale_reason(
    frame: RGBDFrame, prev_ts: float, clock: Callable[[], float] | None, max_age_s: float
) -> str | None:
    """Why ``frame`` cannot be trusted as the body's pose now (its timestamp did not advance
    past ``prev_ts``, or on ``clock`` it is older than ``max_age_s``), or None."""
    if not frame.timestamp > prev_ts:
        return f"stale frame (timestamp {frame.timestamp:.3f} s did not advance)"
    if clock is not None:
        age = float(clock()) - frame.timestamp
        if age > max_age_s + 1e-9:
            return f"stale frame ({age * 1e3:.0f} ms old)"
    return None


def safe_stop(actuator: Actuator) -> None:
    """Stop the actuator; a failing stop is reported, never allowed to mask the run's end."""
    try:
        actuator.stop()
    except Exception as e:  # noqa: BLE001 - the robot's own watchdog is the last line
        warnings.warn(f"actuator.stop() failed: {describe_error(e)}", RuntimeWarning, stacklevel=2)


def run_gt_servo(
    ident: Identification,
    actuator: Actuator,
    true_config: Callable[[], np.ndarray],
    q_goal: np.ndarray,
    cfg: ControllerConfig,
    *,
    truth: Callable[[], tuple[float, float]] | None = None,
) -> ServoResult:
    """The same controller fed true configurations (paper Fig. 5's ground-truth baseline).

    ``true_config()`` returns q (6,) of the true pose through the identified map f.
    """
    ctl = ConfigController(ident, cfg)
    log: dict[str, list] = {k: [] for k in ("q", "u", "error_t_m", "error_r_deg",
                                            "true_error_t_m", "true_error_r_deg")}  # fmt: skip
    q = true_config()
    q_start = q.copy()
    status, converged, k = "max_steps", False, 0
    try:
        for k in range(1, cfg.max_steps + 1):  # noqa: B007 (k is the step count returned)
            u, info = ctl(q, q_goal)
            actuator.apply(u, ident.dt)
            q = true_config()
            log["q"].append(q)
            log["u"].append(u)
            log["error_t_m"].append(float(info.error_t))
            log["error_r_deg"].append(float(np.degrees(info.error_r)))
            if truth is not None:
                et, er = truth()
                log["true_error_t_m"].append(et)
                log["true_error_r_deg"].append(er)
            if bool(info.done):
                status, converged = "converged", True
                break
    finally:
        actuator.stop()
    return ServoResult(status, converged, k, np.asarray(q_goal), q_start,
                       {key: np.asarray(v, np.float64) for key, v in log.items()})  # fmt: skip
