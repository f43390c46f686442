"""The RVR's 1-DoF servo (``AxisServo``): PD on one scalar configuration through the fitted M.

The scalar is the distance along the discovered translation axis, or the angle about the
discovered rotation axis, driven through the matching entry of the (d × 2) M with the other
input held at 0. Rotation goals are reached by the shortest turn and the angle is unwrapped
step by step, so a goal across ±180° is not a 360° detour. The steps run in the one servo loop
(``pipeline.loop``) with ``_AxisPolicy``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.control import AXIS_SERVO
from kpservo.control.pd import make_pd_controller, pd_init, pd_restart, pd_step
from kpservo.geometry.se2 import wrap_angle
from kpservo.pipeline.estimate import PoseEstimate
from kpservo.pipeline.identification import Identification
from kpservo.pipeline.loop import InnovationGate, ServoLoop, ServoResult
from kpservo.pipeline.rvr.excitation import INPUT_OF_DOF, SLOT_OF_DOF
from kpservo.pipeline.rvr.identify import AxisModel
from kpservo.pipeline.rvr.tracking import PoseTracker, TrackingConfig
from kpservo.rgbd import RGBDFrame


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
        max_innovation_t_m, max_innovation_r_deg: a tracked pose further than this from the
            prediction (last trusted s plus gain · u · dt) is not trusted and re-acquired
            (``pipeline.loop.InnovationGate``); None = no check (the default: the RVR's
            tracker re-acquires by its own inlier count).
    """

    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    kp: float = AXIS_SERVO.kp  # controller defaults and their reasons: control.settings
    kd: float = AXIS_SERVO.kd
    derivative_alpha: float = AXIS_SERVO.derivative_alpha
    # The servo's own command limits, inside the RVR's (2 m/s, 624°/s) and the run script's
    # safety caps (conf/hardware/limits.yaml): the 1-DoF PD needs far less on 1 m of floor.
    max_linear_m_s: float = 0.4
    max_angular_rad_s: float = 1.5
    tol_t_m: float = AXIS_SERVO.tol_t_m
    tol_r_deg: float = AXIS_SERVO.tol_r_deg
    hold_steps: int = AXIS_SERVO.hold_steps
    max_steps: int = AXIS_SERVO.max_steps
    max_lost: int = 50
    max_frame_age_s: float | None = None
    max_innovation_t_m: float | None = None
    max_innovation_r_deg: float | None = None

    def __post_init__(self) -> None:
        for name in ("max_frame_age_s", "max_innovation_t_m", "max_innovation_r_deg"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be positive or None, got {v}")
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
        # NumPy in, one device_get out: eager jnp.asarray calls, an eager index into u6 and a
        # transfer per field read cost ~0.5 ms a step on a CPU, ~20× the compiled step.
        u6, self.state, info = self._step(self.params, self.state, q, g)
        u6, info = jax.device_get((u6, info))
        u = np.zeros(2)
        v = float(u6[self.slot])
        u[self.col] = v if np.isfinite(v) else 0.0  # never send NaN to an actuator
        return u, info


def scalar_config(ident: Identification, axis: AxisModel, est: PoseEstimate) -> float:
    """The scalar configuration s of a pose (m or rad, rotation in (−π, π]), signed so that a
    positive command increases it: s = sign(gain) · q[slot] (forward / counter-clockwise, as
    the RVR's v and ω), whatever sign the PCA gave the axis. s = 0 at I_0."""
    q = config_of(ident.space, est.R, est.t)
    return float(np.sign(axis.gain) * q[axis.slot])


# One compiled call instead of ~20 eagerly dispatched ops (~ms on a CPU) per control step.
_to_config = jax.jit(lambda space, R, t: space.to_config(R, t))


def config_of(space, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``space.to_config(R, t)`` for one pose, NumPy in and out: R (3, 3), t (3,) metres ->
    q (6,) float32. The NumPy arguments go to the compiled call as they are (an eager
    ``jnp.asarray`` each costs as much as the call)."""
    return np.asarray(_to_config(space, np.asarray(R, np.float32), np.asarray(t, np.float32)))


def innovation_gate(cfg: AxisServoConfig) -> InnovationGate | None:
    """The loop's innovation gate of an RVR servo, or None where both limits are off."""
    if cfg.max_innovation_t_m is None and cfg.max_innovation_r_deg is None:
        return None
    return InnovationGate(cfg.max_innovation_t_m, cfg.max_innovation_r_deg)


class ScalarPolicy:
    """A 1-DoF PD on a scalar s measured by a ``PoseTracker`` (the loop's policy protocol).

    Subclasses say how a pose becomes s (``_measure``) and keep what goes with it.
    ``done_first`` is False (the 1-DoF servo) or True (each leg of the planar plan).
    """

    num_inputs = 2

    def __init__(self, tracker: PoseTracker, pd: _ScalarPD, gain: float, s: float,
                 s_goal: float, done_first: bool) -> None:  # fmt: skip
        self.tracker, self.pd, self.gain = tracker, pd, float(gain)
        self.s, self.s_goal, self.s_pred = float(s), float(s_goal), float(s)
        self.done_first = done_first
        self.est: PoseEstimate | None = None
        self.tried = False

    def command(self):
        u, info = self.pd(self.s, self.s_goal)
        return u, bool(info.done)

    def predict(self, u: np.ndarray, dt: float) -> None:
        self.s_pred += self.gain * float(u[self.pd.col]) * dt

    def track(self, frame: RGBDFrame):
        n_acq = self.tracker.acquisitions
        self.est = self.tracker.update(frame)  # re-acquires itself when lost or thinned out
        self.tried = self.tracker.acquisitions > n_acq
        if self.est is None:
            return "pose lost, re-acquisition failed", None
        self.s_new = self._measure(self.est)
        return None, "re-acquired" if self.tried else None

    def innovation(self) -> np.ndarray:
        d = np.zeros(6)
        d[self.pd.slot] = self.s_new - self.s_pred
        return d

    def reacquire(self, frame: RGBDFrame) -> bool:
        if self.tried:  # at most one re-identification a frame
            return False
        est = self.tracker.acquire(frame)
        if est is None:
            return False
        self.est, self.s_new = est, self._measure(est)
        return True

    def accept(self) -> None:
        self.s = self.s_pred = self.s_new

    def restart(self) -> None:
        self.pd.restart()

    def _measure(self, est: PoseEstimate) -> float:
        raise NotImplementedError


class _AxisPolicy(ScalarPolicy):
    def __init__(self, servo: AxisServo, s_start: float, s_goal: float) -> None:
        axis = servo.axis
        pd = _ScalarPD(axis.dof, abs(axis.gain), servo.ident.dt, servo.cfg)
        super().__init__(servo.tracker, pd, abs(axis.gain), s_start, s_goal, done_first=False)
        self.ident, self.axis, self.raw, self.s_start = servo.ident, axis, s_start, s_start

    def _measure(self, est: PoseEstimate) -> float:
        new = scalar_config(self.ident, self.axis, est)
        self.raw_new = new
        # Unwrap by the per-step increment (|Δ| < π at any sane rate).
        return self.s + float(wrap_angle(new - self.raw)) if self.axis.dof == "rotation" else new

    def accept(self) -> None:
        super().accept()
        self.raw = self.raw_new

    def row(self, tracked: bool) -> dict:
        est = self.est if tracked else None
        return {"s": self.s, "error": self.s_goal - self.s,
                "num_inliers": est.num_inliers if est is not None else 0}  # fmt: skip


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
    ) -> ServoResult:
        """Servo from where the body is to ``goal`` (m or rad in the signed ``s`` of
        ``scalar_config``: 0 at I_0, positive forward / counter-clockwise; ``relative``: from
        the start).

        A rotation goal is reached by the shortest turn unless ``relative`` (then exactly
        ``goal`` radians, e.g. 2π for a full turn). ``truth()`` is logged, never used.

        Faults are handled by the one loop as in ``Servo.run``: an untrusted step (no frame, a
        stale frame, no trusted pose after re-acquisition) commands zero and the loop resumes
        once a trusted pose comes back; a failing actuator or source ends the run
        "aborted: ..." with the robot stopped. ``clock`` (the source's clock now) enables the
        frame-age check; ``tracker_hook`` wraps every tracker made.

        Returns:
            ``ServoResult``: start/goal/final are s (m or rad, rotation unwrapped from the
            start); ``log`` adds s (K,), error (K,) and num_inliers (K,).
        """
        cfg, axis = self.cfg, self.axis
        self.tracker.tracker_hook = tracker_hook
        loop = ServoLoop(
            source, actuator, self.ident.dt, max_lost=cfg.max_lost, clock=clock,
            max_frame_age_s=cfg.max_frame_age_s, gate=innovation_gate(cfg), truth=truth,
            on_step=on_step, log_keys=("s", "error", "num_inliers"),
        )  # fmt: skip
        run: dict[str, Any] = {"policy": None}

        def start(frame: RGBDFrame) -> bool:
            est = self.tracker.acquire(frame)
            if est is None:
                return False
            s_start = scalar_config(self.ident, axis, est)
            if relative:
                s_goal = s_start + float(goal)
            elif axis.dof == "rotation":
                s_goal = s_start + float(wrap_angle(goal - s_start))
            else:
                s_goal = float(goal)
            run["policy"] = _AxisPolicy(self, s_start, s_goal)
            return True

        status, k = loop.serve(start, lambda: loop.run(run["policy"], cfg.max_steps))
        p = run["policy"]
        if p is None:
            return loop.result(status, k, math.nan, math.nan, math.nan)
        return loop.result(status, k, p.s_start, p.s_goal, p.s)
