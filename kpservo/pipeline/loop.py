"""The one servo loop: the fault semantics every servo shares, around a policy that knows its
own controller and measurement.

``ServoLoop`` owns a run on an ``RGBDSource`` and an ``Actuator``: the start frame through
timeouts (``first_frame``), then per step control → ``apply_and_capture`` → the stale/age
checks → the policy's measurement → the innovation gate → re-identification against I_0 when
the measurement failed. A step that cannot be trusted commands exactly zero (the robot is
stopped at once); the next trusted step resumes with a controller restart (``pd_restart``).
After ``max_lost`` untrusted steps in a row the run ends "lost: ...", a failing device ends it
"aborted: ...", and the robot is stopped on every way out (Ctrl-C stops it and propagates).
One ``ServoResult`` with its events comes back for every servo.

A *policy* (``Policy``) is one controller on one measurement: the T-shape's configuration-space
PD (``pipeline.servo``), the RVR's 1-DoF PD and each turn/drive leg of its planar plan
(``pipeline.rvr``), and the ground-truth baseline, whose measurement reads the truth (it runs
without a camera: ``source=None``).

The ``done`` order (``Policy.done_first``): by default a converged PD ends the run after its
command was applied and the step that followed was tracked (the T-shape and the 1-DoF servo);
with ``done_first`` it ends as soon as the PD reports done, before applying that command (each
leg of the planar plan, so that a leg that is already there costs no step and the next leg
starts from a body at rest). Each path keeps the order it had before the loops were merged.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from kpservo.pipeline.protocols import Actuator, RGBDSource
from kpservo.rgbd import RGBDFrame


@dataclass
class ServoResult:
    """Outcome and per-step log of one servo run (every servo returns one).

    Attributes:
        status: "converged", "max_steps", "max_rounds" (planar plan), "lost: <reason>" (the
            pose stayed untrustworthy longer than ``max_lost`` steps, or the start image could
            not be matched) or "aborted: <reason>" (the actuator or the source failed; the
            robot was stopped).
        converged: bool. steps: control steps taken.
        start, goal, final: the policy's configuration at the start, its goal and its last
            trusted value: q (6,) for the T-shape, the scalar s (m or rad) of the 1-DoF servo,
            (x, y, heading) of the planar servo; NaN where the start could not be measured.
        log: per-step arrays. Every servo: u (K, m), held (K,) (True where the step commanded
            zero because the pose was not trusted), step_s (K,) compute time per step (the
            actuator and the capture taken out), ``true_<key>`` (K, ...) where a truth callback
            was given; plus the policy's own (see each servo).
        events: (step, what happened) for every step that was not a plain tracked step:
            "no frame", "stale frame", "pose not ok", "innovation ...", "re-acquired",
            "resumed after n held steps", "aborted: ...". Steps count from 1 over the whole
            run (the planar servo's legs continue the count; ``log["segment"]`` says which).
        segments: planar servo only: the legs flown, dicts (kind, target, status, steps).
    """

    status: str
    converged: bool
    steps: int
    start: Any
    goal: Any
    log: dict[str, np.ndarray]
    events: list[tuple[int, str]] = field(default_factory=list)
    final: Any = None
    segments: list[dict] = field(default_factory=list)


class Policy(Protocol):
    """One controller on one measurement, stepped by ``ServoLoop.run``.

    Attributes:
        num_inputs: size of the command u.
        done_first: end the run when the PD reports done, before applying that command
            (default False: after the next tracked step; see the module docstring).
    """

    num_inputs: int
    done_first: bool

    def command(self) -> tuple[np.ndarray, bool]:
        """u (num_inputs,) from the last trusted measurement, and whether the PD is done."""
        ...

    def predict(self, u: np.ndarray, dt: float) -> None:
        """``u`` was applied for ``dt``: advance the prediction the innovation gate uses."""
        ...

    def track(self, frame: RGBDFrame | None) -> tuple[str | None, str | None]:
        """Measure the pose in ``frame`` -> (why it is not trusted or None, a note to log as an
        event even when it is, e.g. "re-acquired")."""
        ...

    def innovation(self) -> np.ndarray:
        """(6,) candidate minus predicted configuration ([translation m; rotation rad])."""
        ...

    def reacquire(self, frame: RGBDFrame) -> bool:
        """Re-identify against I_0 after a failed measurement; False when that fails (or was
        already tried on this frame)."""
        ...

    def accept(self) -> None:
        """Adopt the step's measurement as the body's pose."""
        ...

    def restart(self) -> None:
        """Forget the PD's derivative history after held steps it did not see."""
        ...

    def row(self, tracked: bool) -> dict:
        """The policy's entries of this step's log row (``tracked``: ``track`` ran)."""
        ...


@dataclass(frozen=True)
class InnovationGate:
    """A measured pose further than this from the prediction is not trusted (a tracker gone
    wrong can still give RANSAC a consistent set). A non-finite pose never is.

    Attributes:
        max_t_m, max_r_deg: translation / rotation limits; None = no check of that part.
    """

    max_t_m: float | None = None
    max_r_deg: float | None = None

    def __call__(self, d: np.ndarray) -> str | None:
        """(6,) configuration residual -> None if it is within the limits, else why not."""
        d = np.asarray(d, np.float64)
        dt_m, dr = float(np.linalg.norm(d[:3])), float(np.degrees(np.linalg.norm(d[3:])))
        if not np.all(np.isfinite(d)):
            return "non-finite pose"
        if self.max_t_m is not None and dt_m > self.max_t_m:
            return f"innovation {dt_m * 1e3:.0f} mm"
        if self.max_r_deg is not None and dr > self.max_r_deg:
            return f"innovation {dr:.1f} deg"
        return None


class ServoLoop:
    """One servo run's fault handling, log and events (see the module docstring).

    Args:
        source: the camera (None: the policy measures without frames, e.g. ground truth).
        actuator: the robot. dt: control period, seconds.
        max_lost: consecutive untrusted steps (no frame, stale frame, lost pose, failed
            re-acquisition) ridden out with the robot stopped before the run gives up; the
            start frame is tried ``max_lost + 1`` times.
        max_frame_age_s: a frame older than this on ``clock`` is not trusted (None: one
            control period); a frame whose timestamp does not advance never is.
        clock: () -> now on the source's clock (None: only repeated timestamps are caught).
        gate: the innovation gate, or None for none.
        truth: () -> dict, logged as ``true_<key>`` after every step, never used for control.
        on_step: (k, frame, row) after every trusted step. progress: (k, max_steps) likewise.
        log_keys: keys that exist in the log even when no step wrote them.
    """

    def __init__(
        self,
        source: RGBDSource | None,
        actuator: Actuator,
        dt: float,
        *,
        max_lost: int,
        max_frame_age_s: float | None = None,
        clock: Callable[[], float] | None = None,
        gate: InnovationGate | None = None,
        truth: Callable[[], dict] | None = None,
        on_step: Callable[[int, RGBDFrame | None, dict], None] | None = None,
        progress: Callable[[int, int], None] | None = None,
        log_keys: tuple[str, ...] = (),
    ) -> None:
        self.source, self.actuator, self.dt = source, actuator, float(dt)
        self.max_lost = int(max_lost)
        self.max_age = self.dt if max_frame_age_s is None else float(max_frame_age_s)
        self.clock, self.gate, self.truth = clock, gate, truth
        self.on_step, self.progress = on_step, progress
        self.log: dict[str, list] = {k: [] for k in (*log_keys, "u", "held", "step_s")}
        self.events: list[tuple[int, str]] = []
        self.prev_ts = -np.inf
        self.steps = 0  # steps over the whole run (legs of a plan continue the count)

    def start(self, acquire: Callable[[RGBDFrame | None], bool]) -> str | None:
        """Wait for the start frame (through timeouts) and let ``acquire`` measure it ->
        None, or the status the run ends with (the robot is then stopped)."""
        if self.source is None:  # a policy that measures without frames
            return None if acquire(None) else "lost: the start could not be measured"
        try:
            frame = first_frame(self.source, self.max_lost + 1)
        except Exception as e:
            safe_stop(self.actuator)
            return f"aborted: source failed: {describe_error(e)}"
        if not acquire(frame):
            safe_stop(self.actuator)
            return "lost: the start image could not be matched to I_0"
        self.prev_ts = frame.timestamp
        return None

    def serve(self, acquire: Callable, body: Callable[[], tuple[str, int]]) -> tuple[str, int]:
        """``start(acquire)``, then ``body()`` (one or more ``run``) with the robot stopped on
        every way out -> (status, steps); (the start's status, 0) when the start failed."""
        why = self.start(acquire)
        if why is not None:
            return why, 0
        try:
            return body()
        finally:
            safe_stop(self.actuator)

    def run(self, policy: Policy, max_steps: int) -> tuple[str, int]:
        """Step ``policy`` until it converges, is lost, aborts or ``max_steps`` pass ->
        (status, steps of this policy). The caller stops the robot (``safe_stop`` in a
        ``finally``) once the run, which may chain several policies, is over."""
        lost, trusted, k = 0, True, 0
        for k in range(1, max_steps + 1):
            t_step = time.perf_counter()
            done = False
            if trusted:
                u, done = policy.command()
                if done and policy.done_first:
                    return "converged", k
            else:
                u = np.zeros(policy.num_inputs)
            t_io = time.perf_counter()
            frame, why, abort = self._apply_and_capture(u)
            t_io = time.perf_counter() - t_io
            if abort:
                self.events.append((self.steps + 1, abort))
                return abort, k
            self.steps += 1
            policy.predict(u, self.dt)
            tracked = why is None
            if tracked:
                if frame is not None:
                    self.prev_ts = frame.timestamp
                why, note = policy.track(frame)
                if note:
                    self.events.append((self.steps, note))
                if why is None and self.gate is not None:
                    why = self.gate(policy.innovation())
                if why is not None and frame is not None and policy.reacquire(frame):
                    self.events.append((self.steps, f"{why}: re-acquired"))
                    why = None
            if why is not None:
                safe_stop(self.actuator)
                self.events.append((self.steps, why))
                lost += 1
                self._record(policy.row(tracked), u, not trusted, t_step, t_io)
                trusted = False
                if lost > self.max_lost:
                    return f"lost: pose untrustworthy for {lost} steps (last: {why})", k
                continue
            if not trusted:
                self.events.append((self.steps, f"resumed after {lost} held steps"))
                policy.restart()
            lost = 0
            policy.accept()
            was_trusted, trusted = trusted, True
            row = self._record(policy.row(tracked), u, not was_trusted, t_step, t_io)
            if self.on_step is not None:
                self.on_step(k, frame, row)
            if self.progress is not None:
                self.progress(k, max_steps)
            if was_trusted and done:
                return "converged", k
        return "max_steps", k

    def result(self, status: str, steps: int, start, goal, final, **kw) -> ServoResult:
        """The run's ``ServoResult`` (``converged`` from ``status``)."""
        log = {}
        for key, v in self.log.items():
            log[key] = np.asarray(v) if key.startswith("true_") else np.asarray(v, np.float64)
        return ServoResult(status, status == "converged", steps, start, goal, log,
                           self.events, final, **kw)  # fmt: skip

    def _apply_and_capture(self, u):
        if self.source is None:  # a policy that measures without frames (ground truth)
            try:
                self.actuator.apply(u, self.dt)
            except Exception as e:
                return None, None, f"aborted: actuator failed: {describe_error(e)}"
            return None, None, None
        return apply_and_capture(self.actuator, u, self.dt, self.source, self.prev_ts,
                                 self.clock, self.max_age)  # fmt: skip

    def _record(self, row: dict, u, held: bool, t_step: float, t_io: float) -> dict:
        row = dict(row, u=np.asarray(u, np.float64), held=held)
        if self.truth is not None:
            row.update({f"true_{key}": v for key, v in self.truth().items()})
        # compute time of the step, without the actuator/capture (rendering in the sim)
        row["step_s"] = time.perf_counter() - t_step - t_io
        for key, v in row.items():
            self.log.setdefault(key, []).append(v)
        return row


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
    """One step's I/O -> (frame, why it is untrusted, abort status).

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
