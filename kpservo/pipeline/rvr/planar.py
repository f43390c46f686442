"""The RVR to a planar goal (x, y, heading) by turn–drive–turn through its two 1-DoF spaces.

Brockett (1983) rules out one smooth time-invariant feedback for a nonholonomic base, so the
plan switches between 1-DoF PD legs: turn to face the goal, drive to it, turn to the goal
heading, and re-plan when the residual is above tolerance. Each leg is one policy of the one
servo loop (``pipeline.loop``); the legs share the run's clock, log and events.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from kpservo.geometry import so3
from kpservo.geometry.se2 import wrap_angle
from kpservo.pipeline.estimate import PoseEstimate
from kpservo.pipeline.identification import Identification
from kpservo.pipeline.loop import ServoLoop, ServoResult
from kpservo.pipeline.rvr.axis import AxisServoConfig, ScalarPolicy, _ScalarPD, innovation_gate
from kpservo.pipeline.rvr.identify import AxisModel
from kpservo.pipeline.rvr.tracking import PoseTracker
from kpservo.rgbd import RGBDFrame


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
        psi = float(self.normal @ so3.log_np(R))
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


class _LegPolicy(ScalarPolicy):
    """One leg: PD on the heading (turn) or on the distance along the heading at the leg's
    start (drive); it ends as soon as the PD reports done (``done_first``)."""

    def __init__(self, servo: PlanarServo, seg: Segment, state: np.ndarray, goal, index: int):
        m, cfg, dt = servo.model, servo.cfg.axis, servo.ident.dt
        self.model, self.kind, self.index, self.state = m, seg.kind, index, state
        if seg.kind == "turn":
            pd, gain = _ScalarPD("rotation", m.gain_w, dt, cfg), m.gain_w
            s_goal = float(wrap_angle(seg.target - state[2]))
        else:
            pd, gain = _ScalarPD("translation", m.gain_v, dt, cfg), m.gain_v
            self.heading = np.array([math.cos(state[2]), math.sin(state[2])])
            self.origin = state[:2].copy()
            # The goal's projection on the current heading (negative = reverse): absorbs the
            # small aim error left by the first turn.
            s_goal = float(self.heading @ (goal[:2] - self.origin))
        super().__init__(servo.tracker, pd, gain, 0.0, s_goal, done_first=True)

    def _measure(self, est: PoseEstimate) -> float:
        self.state_new = new = self.model.state(est.R, est.t)
        if self.kind == "turn":
            return self.s + float(wrap_angle(new[2] - self.state[2]))
        return float(self.heading @ (new[:2] - self.origin))

    def accept(self) -> None:
        super().accept()
        self.state = self.state_new

    def row(self, tracked: bool) -> dict:
        return {"state": self.state, "segment": self.index}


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
    ) -> ServoResult:
        """From where the body is to ``goal`` (x, y, heading) in the model's plane.

        ``truth()`` is logged after every step, never used for control. Faults are handled by
        the one loop as in ``AxisServo.run`` (``clock``, ``tracker_hook`` likewise).

        Returns:
            ``ServoResult`` with status "converged", "max_rounds", "lost: ..." or
            "aborted: ..."; start/goal/final are (x, y, heading); ``segments`` lists the legs
            flown (kind, target, status, steps); ``log`` adds state (K, 3) and segment (K,).
        """
        cfg = self.cfg
        goal = np.asarray(goal, np.float64)
        self.tracker.tracker_hook = tracker_hook
        loop = ServoLoop(
            source, actuator, self.ident.dt, max_lost=cfg.axis.max_lost, clock=clock,
            max_frame_age_s=cfg.axis.max_frame_age_s, gate=innovation_gate(cfg.axis),
            truth=truth, log_keys=("state", "segment"),
        )  # fmt: skip
        segments: list[dict] = []
        run = {"start": np.full(3, np.nan), "state": np.full(3, np.nan)}

        def start(frame: RGBDFrame) -> bool:
            est = self.tracker.acquire(frame)
            if est is not None:
                run["start"] = run["state"] = self.model.state(est.R, est.t)
            return est is not None

        def plan_and_fly() -> tuple[str, int]:
            for _ in range(cfg.max_rounds):
                plan = plan_turn_drive_turn(run["state"], goal, position_tol_m=cfg.position_tol_m,
                                            allow_reverse=cfg.allow_reverse)  # fmt: skip
                for seg in plan:
                    leg = _LegPolicy(self, seg, run["state"], goal, len(segments))
                    seg_status, steps = loop.run(leg, cfg.axis.max_steps)
                    run["state"] = leg.state
                    segments.append({"kind": seg.kind, "target": seg.target,
                                     "status": seg_status, "steps": steps})  # fmt: skip
                    if seg_status.startswith(("lost", "aborted")):
                        return seg_status, loop.steps
                state = run["state"]
                pos_err = float(np.hypot(*(goal[:2] - state[:2])))
                head_err = abs(float(wrap_angle(goal[2] - state[2])))
                if pos_err <= cfg.position_tol_m and head_err <= math.radians(
                    2 * cfg.axis.tol_r_deg
                ):
                    return "converged", loop.steps
            return "max_rounds", loop.steps

        status, k = loop.serve(start, plan_and_fly)
        return loop.result(status, k, run["start"], goal, run["state"], segments=segments)
