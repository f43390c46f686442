"""Deployment stage (paper Section II-B): goal and start by re-identification, then a PD loop
in the identified configuration space while tracking keypoints.

Each step: control → apply → capture → track S' → RANSAC-KU against P_0 → q → convergence,
run by the one servo loop (``pipeline.loop``) with the configuration-space PD as its policy.
When a step cannot be trusted (no frame in time, a stale frame, RANSAC ``ok=False``, a pose far
from the prediction) the loop commands zero and re-acquires S' by matching against I_0 instead
of driving blind; if the pose stays untrusted it stops the actuator and reports why (see
``Servo.run`` and docs/architecture.md, "Faults").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.control import PIXEL_SERVO, ControllerConfig
from kpservo.control.pd import make_pd_controller, pd_init, pd_restart, pd_step
from kpservo.pipeline.estimate import PoseEstimate, PoseEstimator, PoseEstimatorConfig
from kpservo.pipeline.identification import DepthSamplingConfig, Identification
from kpservo.pipeline.loop import InnovationGate, ServoLoop, ServoResult
from kpservo.pipeline.protocols import Actuator, RGBDSource
from kpservo.rgbd import RGBDFrame
from kpservo.vision.camera import frame_points
from kpservo.vision.matchers import make_matcher
from kpservo.vision.trackers import make_tracker
from kpservo.vision.trackers.anchored import AnchoredLKTracker
from kpservo.vision.trackers.protocol import Tracker


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    """Settings of the servo stage.

    Attributes:
        matcher: re-identification matcher for goal, start and re-acquisition ("sift", ...).
        tracker: temporal tracker inside the loop ("lk").
        depth: depth sampling at keypoints.
        estimator: RANSAC-KU settings.
        controller: PD settings (default ``control.PIXEL_SERVO``; its reasons are there).
        q_filter_alpha: exponential smoothing of the measured q in [0, 1) (0 = off).
        dense_acquisition: re-find the identification's dense keypoints when matching goal,
            start and re-acquisition frames (see ``Servo.acquire``); False = sparse matches only.
        dense_min_inliers: fewest RANSAC inliers for a dense acquisition to be used.
        max_lost: consecutive untrustworthy steps (no frame, stale frame, lost pose,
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
    controller: ControllerConfig = PIXEL_SERVO
    q_filter_alpha: float = 0.0
    dense_acquisition: bool = True
    dense_min_inliers: int = 30
    max_lost: int = 50
    max_frame_age_s: float | None = None
    max_innovation_t_m: float | None = 0.02
    max_innovation_r_deg: float | None = 5.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.q_filter_alpha < 1:
            raise ValueError(f"q_filter_alpha must lie in [0, 1), got {self.q_filter_alpha}")
        if self.max_lost < 0:
            raise ValueError("max_lost must be >= 0")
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
        self.estimator = PoseEstimator(cfg.estimator, ident.reference.intrinsics, seed=cfg.seed)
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
        est = self.estimator(P0, P1, v0 & v1, uv=matches.kpts1, seen=v0)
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
        est = self.estimator(P0, P1, v1 & found, uv=uv, seen=found)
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
        """Servo from wherever the body is now to ``q_goal`` (the one loop, ``ServoLoop``).

        Every step is control → apply → capture → track → RANSAC-KU → checks. A step whose
        pose cannot be trusted (no frame in time, a stale or repeated frame, RANSAC
        ``ok=False``, a pose too far from the prediction) commands zero; on the next fresh
        frame the loop tries its tracks, then re-acquires by matching against I_0, and resumes
        where either gives a trusted pose. After ``max_lost`` untrusted steps in a row it
        gives up ("lost: ..."). If the actuator or the source raises, the robot is stopped and
        the run ends "aborted: ..." with its log; Ctrl-C stops the robot and propagates.
        Convergence is checked after the step that followed a done command (see
        ``pipeline.loop``, "done order").

        Args:
            truth: optional callback -> (true translation error m, rotation error deg) now;
                logged only (``true_error_t_m``, ``true_error_r_deg``), never used for control.
            on_step: called after every trusted step with (k, frame, row) for logging.
            clock: () -> now on the source's clock, for the frame-age check (the sim's
                ``world.time``; ``time.monotonic`` for a live camera). None: only repeated
                timestamps are caught.
            tracker_hook: wraps every tracker the loop makes (fault injection, logging).

        Returns:
            ``ServoResult``: start/goal/final are q (6,); ``log`` adds q (K, 6),
            error_t_m (K,), error_r_deg (K,) (estimated), num_inliers (K,), pose_ok (K,),
            reacquired (K,).
        """
        cfg = self.cfg
        q_goal = np.asarray(q_goal, np.float64)
        if q_goal.shape != (6,) or not np.all(np.isfinite(q_goal)):
            raise ValueError(f"q_goal must be a finite (6,) configuration, got {q_goal!r}")
        policy = _ConfigPolicy(self, q_goal, tracker_hook)
        gate = InnovationGate(cfg.max_innovation_t_m, cfg.max_innovation_r_deg)
        loop = ServoLoop(
            source, actuator, self.ident.dt, max_lost=cfg.max_lost, clock=clock, gate=gate,
            max_frame_age_s=cfg.max_frame_age_s, truth=_truth_dict(truth), on_step=on_step,
            progress=progress, log_keys=_LOG_KEYS,
        )  # fmt: skip
        steps = cfg.controller.max_steps
        status, k = loop.serve(policy.start, lambda: loop.run(policy, steps))
        return loop.result(status, k, policy.q_start, q_goal, policy.q)

    def _start_tracker(self, frame: RGBDFrame, acq: Acquisition, hook) -> Tracker:
        """A new tracker on S', anchored to I_0 where it can (no drift), else to ``frame``."""
        tracker = make_tracker(self.cfg.tracker)
        tracker = hook(tracker) if hook is not None else tracker
        if hasattr(tracker, "reset_anchored"):
            visible = np.ones(acq.uv.shape[0], bool)
            tracker.reset_anchored(self.ident.reference.rgb, acq.ref_uv, frame.rgb, acq.uv, visible)
        else:
            tracker.reset(frame.rgb, acq.uv)
        return tracker


_LOG_KEYS = ("q", "error_t_m", "error_r_deg", "num_inliers", "pose_ok", "reacquired",
             "true_error_t_m", "true_error_r_deg")  # fmt: skip


def _truth_dict(truth: Callable[[], tuple[float, float]] | None) -> Callable[[], dict] | None:
    """(m, deg) truth -> the loop's dict form, logged as true_error_t_m / true_error_r_deg."""
    if truth is None:
        return None
    return lambda: dict(zip(("error_t_m", "error_r_deg"), truth(), strict=True))


class _ConfigPolicy:
    """The T-shape's policy: the configuration-space PD on tracked S' against P_0."""

    done_first = False

    def __init__(self, servo: Servo, q_goal: np.ndarray, tracker_hook) -> None:
        self.servo, self.q_goal, self.hook = servo, q_goal, tracker_hook
        self.ctl = ConfigController(servo.ident, servo.cfg.controller)
        self.num_inputs = self.ctl.num_inputs
        self.q = self.q_start = np.full(6, np.nan)
        self.info = self.est = self.q_new = None
        self.reacquired = self.fresh = False

    def start(self, frame: RGBDFrame) -> bool:
        acq = self.servo.acquire(frame)
        if acq is None:
            return False
        self._adopt(frame, acq)
        self.q = acq.q.copy()
        self.q_start = self.q.copy()
        self.q_expect = self.q.copy()  # where the commands since the last trusted q put it
        return True

    def _adopt(self, frame: RGBDFrame, acq: Acquisition) -> None:
        self.tracker = self.servo._start_tracker(frame, acq, self.hook)
        self.P0 = acq.P0

    def command(self):
        u, self.info = self.ctl(self.q, self.q_goal)
        return u, bool(self.info.done)

    def predict(self, u: np.ndarray, dt: float) -> None:
        self.q_expect = self.q_expect + self.ctl.predicted_step(u, dt)

    def track(self, frame: RGBDFrame):
        self.reacquired, self.q_new = False, None
        uv, vis = self.tracker.step(frame.rgb)
        P, valid = frame_points(frame, uv, **self.servo._ref_depth_kw)
        self.est = self.servo.estimator(self.P0, P, valid & vis, uv=uv, seen=vis)
        if not self.est.ok:
            return "pose not ok", None
        self.q_new = self.servo.config_of(self.est)
        return None, None

    def innovation(self) -> np.ndarray:
        return self.q_new - self.q_expect

    def reacquire(self, frame: RGBDFrame) -> bool:
        acq = self.servo.acquire(frame)
        if acq is None:
            return False
        self._adopt(frame, acq)
        self.est, self.q_new, self.reacquired = acq.estimate, acq.q, True
        return True

    def accept(self) -> None:
        a = self.servo.cfg.q_filter_alpha
        self.q = a * self.q + (1 - a) * self.q_new if (a > 0 and not self.fresh) else self.q_new
        self.q_expect = self.q.copy()
        self.fresh = False

    def restart(self) -> None:
        self.ctl.restart()
        self.fresh = True  # the first pose after held steps is taken as it is, unfiltered

    def row(self, tracked: bool) -> dict:
        est = self.est if tracked else None
        return dict(
            _config_row(self.q, self.info),
            num_inliers=est.num_inliers if est is not None else 0,
            pose_ok=bool(est.ok) if est is not None else False,
            reacquired=tracked and self.reacquired,
        )


def _config_row(q: np.ndarray, info) -> dict:
    return {
        "q": np.asarray(q, np.float64),
        "error_t_m": float(info.error_t) if info is not None else np.nan,
        "error_r_deg": float(np.degrees(info.error_r)) if info is not None else np.nan,
    }


class _TruthPolicy:
    """The ground-truth baseline's policy: the same PD, measuring q from the true pose."""

    done_first = False

    def __init__(self, ctl: ConfigController, q_goal, true_config: Callable[[], np.ndarray]):
        self.ctl, self.q_goal, self.true_config = ctl, q_goal, true_config
        self.num_inputs = ctl.num_inputs
        self.q = self.q_start = self.q_new = None
        self.info = None

    def start(self, frame=None) -> bool:
        self.q = self.true_config()
        self.q_start = self.q.copy()
        return True

    def command(self):
        u, self.info = self.ctl(self.q, self.q_goal)
        return u, bool(self.info.done)

    def predict(self, u, dt) -> None:
        pass

    def track(self, frame):
        self.q_new = self.true_config()
        return None, None

    def innovation(self) -> np.ndarray:
        return np.zeros(6)

    def reacquire(self, frame) -> bool:
        return False

    def accept(self) -> None:
        self.q = self.q_new

    def restart(self) -> None:
        self.ctl.restart()

    def row(self, tracked: bool) -> dict:
        return _config_row(self.q, self.info)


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

    ``true_config()`` returns q (6,) of the true pose through the identified map f. The one
    loop runs it without a camera (its measurement reads the truth, so no step is untrusted);
    the log holds q, u, error_t_m, error_r_deg and the truth.
    """
    policy = _TruthPolicy(ConfigController(ident, cfg), q_goal, true_config)
    loop = ServoLoop(None, actuator, ident.dt, max_lost=0, truth=_truth_dict(truth),
                     log_keys=("q", "error_t_m", "error_r_deg", "true_error_t_m",
                               "true_error_r_deg"))  # fmt: skip
    status, k = loop.serve(policy.start, lambda: loop.run(policy, cfg.max_steps))
    return loop.result(status, k, policy.q_start, np.asarray(q_goal), policy.q)
