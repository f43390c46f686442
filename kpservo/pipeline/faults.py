"""Fault injection for the pipeline's protocols: what a real camera, tracker and robot do wrong.

A :class:`FaultInjector` holds a schedule of :class:`Fault` s and wraps any ``RGBDSource``,
``Actuator`` and tracker (the sim worlds, a replayed recording, the hardware drivers) so that
the servo loops can be tested against them::

    inj = FaultInjector([Fault("freeze", start=10, length=5)], clock=lambda: world.time)
    src, act = inj.source(world), inj.actuator(world)
    servo.run(src, act, q_goal, clock=inj.now, tracker_hook=inj.tracker_hook)

Faults and how they are emulated (``start`` is the index of the capture they first hit, the
start frame being capture 0; actuator faults count ``apply`` calls from 1, so a fault at
``start = k`` strikes in control step k either way):

========================  ==================================================================
``drop``                  ``capture`` raises :class:`~kpservo.pipeline.protocols.SourceTimeout`
                          (no frame within the control period); nothing is consumed.
``freeze``                the previous frame is delivered again, its timestamp unchanged.
``late``                  frames come ``lag`` control periods late: the image and timestamp
                          of capture k − lag (a stale buffer); the source clock runs on.
``depth_storm``           ``invalid_fraction`` of the depth pixels read 0 or NaN (blobs).
``occluder``              a flat grey board in front of ``occluder_box(frame)`` (default: the
                          left half of the body's box from ``body_box``), nearer the camera.
``garbage_tracker``       the tracker returns random pixels (10 % NaN), all flagged visible.
``actuator_raise``        ``apply`` raises :class:`InjectedActuatorError` (link lost).
``actuator_timeout``      ``apply`` blocks ``hang_s`` then raises ``TimeoutError``.
``interrupt``             ``apply`` raises ``KeyboardInterrupt`` (Ctrl-C at that moment).
========================  ==================================================================

Every fault that fired is logged in :attr:`FaultInjector.fired` (kind, capture/apply index).
:class:`CommandMonitor` wraps an actuator and audits every command it is sent (finite, within
limits) for the tests and the fault table.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from kpservo.rgbd import RGBDFrame, SourceTimeout

FRAME_FAULTS = ("drop", "freeze", "late", "depth_storm", "occluder")
TRACKER_FAULTS = ("garbage_tracker",)
ACTUATOR_FAULTS = ("actuator_raise", "actuator_timeout", "interrupt")
KINDS = FRAME_FAULTS + TRACKER_FAULTS + ACTUATOR_FAULTS
RECOVERABLE = FRAME_FAULTS + TRACKER_FAULTS  # the loop is expected to ride these out


class InjectedActuatorError(RuntimeError):
    """The emulated actuator failure (a serial link that went away)."""


@dataclasses.dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` (see the module table) over ``length`` steps from step ``start``.

    Attributes:
        kind: one of ``KINDS``.
        start: first capture (frame/tracker faults, start frame = 0) or ``apply`` (actuator
            faults, first = 1) it hits.
        length: how many consecutive captures / applies it lasts (actuator faults: ≥ 1, the
            first one already fails).
        lag: ``late`` only: control periods of staleness (> 1 means older than a period).
        invalid_fraction: ``depth_storm`` only: fraction of depth pixels made invalid.
        hang_s: ``actuator_timeout`` only: how long ``apply`` blocks before it raises.
    """

    kind: str
    start: int
    length: int = 1
    lag: int = 2
    invalid_fraction: float = 0.9
    hang_s: float = 0.05

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; expected one of {KINDS}")
        if self.start < 0 or self.length < 1:
            raise ValueError(f"need start >= 0 and length >= 1, got {self.start}, {self.length}")
        if self.lag < 1:
            raise ValueError(f"lag must be >= 1 control period, got {self.lag}")
        if not 0 < self.invalid_fraction <= 1:
            raise ValueError(f"invalid_fraction must lie in (0, 1], got {self.invalid_fraction}")
        if self.hang_s < 0:
            raise ValueError(f"hang_s must be >= 0, got {self.hang_s}")

    def active(self, i: int) -> bool:
        return self.start <= i < self.start + self.length


def random_faults(
    rng: np.random.Generator,
    num_steps: int,
    *,
    rate: float = 0.02,
    kinds: Sequence[str] = RECOVERABLE,
    max_length: int = 6,
    first: int = 1,
) -> list[Fault]:
    """A random schedule: at each step a new fault starts with probability ``rate`` (faults
    do not overlap), kind uniform over ``kinds``, length uniform in 1..``max_length``."""
    if not 0 <= rate <= 1:
        raise ValueError(f"rate must lie in [0, 1], got {rate}")
    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"unknown fault kind {k!r}")
    out: list[Fault] = []
    i = first
    while i < num_steps:
        if rng.random() < rate:
            f = Fault(str(rng.choice(list(kinds))), i, int(rng.integers(1, max_length + 1)))
            out.append(f)
            i += f.length + 1
        else:
            i += 1
    return out


def body_box_from_world(world: Any, points_body: np.ndarray) -> Callable[[RGBDFrame], tuple]:
    """A ``body_box`` for the sim worlds: the box of ``points_body`` (B frame) projected at the
    body's true pose now (``world.project_points``; ground truth places the fault only)."""

    def box(frame: RGBDFrame) -> tuple[int, int, int, int]:
        uv, _ = world.project_points(points_body)
        x0, y0 = np.floor(uv.min(axis=0)).astype(int)
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
        return int(x0), int(y0), int(x1), int(y1)

    return box


class FaultInjector:
    """Owns a fault schedule and the wrappers that carry it out (see the module docstring).

    Args:
        faults: the schedule.
        clock: () -> seconds on the source's clock "now" (the sim's ``world.time``;
            ``time.monotonic`` on hardware). ``now`` exposes it to the servo loop so a stale
            frame can be told from a fresh one.
        body_box: frame -> (x0, y0, x1, y1) of the body in that frame; the occluder covers its
            left half. Default: the whole image's left half.
        dt: the control period, seconds (for ``late``: a frame is ``lag · dt`` old).
        seed: of the garbage tracker's and the depth storm's randomness.
    """

    def __init__(
        self,
        faults: Sequence[Fault] = (),
        *,
        clock: Callable[[], float] | None = None,
        body_box: Callable[[RGBDFrame], tuple[int, int, int, int]] | None = None,
        dt: float = 0.1,
        seed: int = 0,
    ) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.faults = list(faults)
        self.clock = clock or time.monotonic
        self.body_box = body_box
        self.dt = float(dt)
        self.rng = np.random.default_rng(seed)
        self.captures = 0  # captures delivered or failed so far (the index of the next one)
        self.applies = 0
        self.fired: list[tuple[str, int]] = []
        self._history: list[RGBDFrame] = []  # recent fresh frames (late / freeze)
        self._last: RGBDFrame | None = None

    # ---- helpers ----------------------------------------------------------------------------

    def now(self) -> float:
        return float(self.clock())

    def _active(self, i: int, kinds: Sequence[str]) -> Fault | None:
        for f in self.faults:
            if f.kind in kinds and f.active(i):
                return f
        return None

    def active_at(self, i: int) -> str | None:
        """The kind of the fault active at step ``i`` (captures and applies alike), or None."""
        f = self._active(i, KINDS)
        return f.kind if f else None

    def source(self, source: Any) -> FaultySource:
        return FaultySource(source, self)

    def actuator(self, actuator: Any) -> FaultyActuator:
        return FaultyActuator(actuator, self)

    def tracker_hook(self, tracker: Any) -> FaultyTracker:
        """Wrap a freshly made tracker (the servo loops call this on every (re)start)."""
        return FaultyTracker(tracker, self)

    # ---- frame faults -----------------------------------------------------------------------

    def _capture(self, source: Any) -> RGBDFrame:
        i = self.captures
        self.captures += 1
        f = self._active(i, FRAME_FAULTS)
        if f is not None and f.kind == "drop":
            self.fired.append(("drop", i))
            raise SourceTimeout(f"injected fault: frame {i} dropped")
        if f is not None and f.kind == "freeze" and self._last is not None:
            self.fired.append(("freeze", i))
            return self._last
        frame = source.capture()
        self._history.append(frame)
        del self._history[:-8]
        if f is not None and f.kind == "late":
            self.fired.append(("late", i))
            # the buffer from lag periods ago (or the oldest we have)
            old = self._history[max(0, len(self._history) - 1 - f.lag)]
            stamp = min(old.timestamp, self.now() - f.lag * self.dt)
            frame = dataclasses.replace(old, timestamp=stamp)
        elif f is not None and f.kind == "depth_storm":
            self.fired.append(("depth_storm", i))
            frame = self._storm(frame, f.invalid_fraction)
        elif f is not None and f.kind == "occluder":
            self.fired.append(("occluder", i))
            frame = self._occlude(frame)
        self._last = frame
        return frame

    def _storm(self, frame: RGBDFrame, fraction: float) -> RGBDFrame:
        import cv2

        h, w = frame.depth.shape
        # blobs: threshold a smoothed noise field at the requested quantile
        noise = cv2.GaussianBlur(self.rng.random((h, w)).astype(np.float32), (0, 0), 4.0)
        bad = noise <= np.quantile(noise, fraction)
        depth = frame.depth.copy()
        nan_half = self.rng.random((h, w)) < 0.5
        depth[bad & nan_half] = np.nan
        depth[bad & ~nan_half] = 0.0
        return dataclasses.replace(frame, depth=depth)

    def _occlude(self, frame: RGBDFrame) -> RGBDFrame:
        h, w = frame.depth.shape
        if self.body_box is not None:
            x0, y0, x1, y1 = self.body_box(frame)
            x1 = (x0 + x1) // 2  # the left half of the body
        else:
            x0, y0, x1, y1 = 0, 0, w // 2, h
        x0, x1 = max(0, x0 - 4), min(w, x1)
        y0, y1 = max(0, y0 - 4), min(h, y1 + 4)
        rgb, depth = frame.rgb.copy(), frame.depth.copy()
        if x1 > x0 and y1 > y0:
            # a textured board (so trackers find something to latch on to), 15 cm nearer
            yy, xx = np.mgrid[y0:y1, x0:x1]
            tex = (96 + 64 * (((xx // 6) + (yy // 6)) % 2)).astype(np.uint8)
            rgb[y0:y1, x0:x1] = tex[..., None]
            region = depth[y0:y1, x0:x1]
            ok = np.isfinite(region) & (region > 0)
            z = float(np.median(region[ok])) if ok.any() else 1.0
            depth[y0:y1, x0:x1] = max(0.05, z - 0.15)
        return dataclasses.replace(frame, rgb=rgb, depth=depth)

    # ---- tracker and actuator faults --------------------------------------------------------

    def _track(self, tracker: Any, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = self.captures - 1  # the frame being tracked
        uv, vis = tracker.step(image)
        if self._active(i, TRACKER_FAULTS) is None:
            return uv, vis
        self.fired.append(("garbage_tracker", i))
        h, w = image.shape[:2]
        n = uv.shape[0]
        junk = self.rng.uniform([0, 0], [w - 1, h - 1], (n, 2)).astype(np.float32)
        junk[self.rng.random(n) < 0.1] = np.nan
        return junk, np.ones(n, bool)

    def _apply(self, actuator: Any, u: np.ndarray, dt: float) -> None:
        self.applies += 1
        i = self.applies
        f = self._active(i, ACTUATOR_FAULTS)
        if f is None:
            actuator.apply(u, dt)
            return
        self.fired.append((f.kind, i))
        if f.kind == "actuator_raise":
            raise InjectedActuatorError(f"injected fault: actuator link lost at command {i}")
        if f.kind == "actuator_timeout":
            time.sleep(f.hang_s)
            raise TimeoutError(f"injected fault: actuator did not answer command {i}")
        raise KeyboardInterrupt(f"injected Ctrl-C at command {i}")


class _Faulty:
    """Holds the wrapped device (``inner``) and the injector that carries the faults out."""

    def __init__(self, inner: Any, injector: FaultInjector) -> None:
        self.inner = inner
        self.injector = injector


class FaultySource(_Faulty):
    """An ``RGBDSource`` with the injector's frame faults (see ``FaultInjector``)."""

    intrinsics = property(lambda self: self.inner.intrinsics, doc="the wrapped source's")

    def capture(self) -> RGBDFrame:
        return self.injector._capture(self.inner)

    def close(self) -> None:
        self.inner.close()


class FaultyActuator(_Faulty):
    """An ``Actuator`` with the injector's actuator faults; ``stop`` always reaches the robot."""

    num_inputs = property(lambda self: self.inner.num_inputs, doc="the wrapped actuator's")

    def apply(self, u: np.ndarray, dt: float) -> None:
        self.injector._apply(self.inner, u, dt)

    def stop(self) -> None:
        self.inner.stop()


class FaultyTracker(_Faulty):
    """A tracker whose ``step`` returns garbage while a ``garbage_tracker`` fault is active."""

    def __init__(self, tracker: Any, injector: FaultInjector) -> None:
        super().__init__(tracker, injector)
        self.name = f"faulty({getattr(tracker, 'name', type(tracker).__name__)})"

    def __getattr__(self, name: str) -> Any:  # reset, reset_anchored, track, ...
        return getattr(self.inner, name)

    def step(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.injector._track(self.inner, image)


class CommandMonitor:
    """An ``Actuator`` pass-through that audits every command (never alters one).

    Attributes:
        commands: every ``u`` sent, in order (copies). stops: number of ``stop`` calls.
        violations: (index, reason) of each command that was non-finite, of the wrong size or
            outside ``limits``. last: "apply" or "stop", whichever came last.
    """

    def __init__(self, actuator: Any, limits: Sequence[float] | None = None) -> None:
        self.inner = actuator
        self.limits = None if limits is None else np.asarray(limits, np.float64)
        self.commands: list[np.ndarray] = []
        self.violations: list[tuple[int, str]] = []
        self.stops = 0
        self.last = ""

    num_inputs = property(lambda self: self.inner.num_inputs, doc="the wrapped actuator's")

    def apply(self, u: np.ndarray, dt: float) -> None:
        u = np.array(u, np.float64, copy=True).reshape(-1)
        i = len(self.commands)
        self.commands.append(u)
        if u.shape != (self.num_inputs,):
            self.violations.append((i, f"shape {u.shape}"))
        elif not np.all(np.isfinite(u)):
            self.violations.append((i, f"non-finite {u.tolist()}"))
        elif self.limits is not None and np.any(np.abs(u) > self.limits * (1 + 1e-6)):
            self.violations.append((i, f"outside limits {u.tolist()}"))
        self.last = "apply"
        self.inner.apply(u, dt)

    def stop(self) -> None:
        self.stops += 1
        self.last = "stop"
        self.inner.stop()
