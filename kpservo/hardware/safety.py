"""The run script's safety layer: ``SafeActuator`` (velocity caps, duration limit, workspace
check, e-stop) in front of any actuator, and ``EStop`` (a key listener on a text stream)."""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections.abc import Callable

import numpy as np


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
