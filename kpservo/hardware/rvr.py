"""Sphero RVR+ over its UART through ``sphero-sdk``: the pipeline's :class:`Actuator` for the robot.

``u = [linear m/s, angular rad/s]`` (angular positive = counter-clockwise seen from above, a
left turn, as in Sphero's ``drive_rc_si_units``). Safety, in layers:

- velocity limits: commands beyond ``max_linear_m_s`` / ``max_angular_rad_s`` are clipped with
  a ``RuntimeWarning``; a non-finite command stops the robot and raises;
- a watchdog thread stops the robot when no command has arrived for ``watchdog_timeout_s``
  (the RVR's own firmware timeout of 2 s is the last resort behind it);
- the context manager stops the robot on any exception, and SIGINT/SIGTERM handlers stop it
  before passing the signal on to the handlers that were there before (restored on close).

Design: the SDK's asyncio client (``SerialAsyncDal``: its serial port, parser, handler and
message encoder, plus its generated command builders) runs on an event loop in a private thread,
and every public method here is synchronous and bounded by a timeout. The SDK's toy class
``SpheroRvrAsync`` is not used on purpose: its constructor replaces the host's logging
configuration (``logging.config.dictConfig`` on the root logger) and runs a firmware check that
goes to the internet and can block on ``input()``. sphero-sdk 0.3.4 on PyPI predates
``drive_rc_si_units``; when the installed SDK lacks it, the same packet (DID 0x16, CID 0x34,
float32 yaw rate °/s, float32 m/s, uint8 flags; Sphero's public API definition) is built from
the SDK's own ``Parameter`` type and sent through the same client. ``drive_mode="raw_motors"``
drives the treads open-loop instead (for old firmware); its speed map is a calibration.
"""

from __future__ import annotations

import asyncio
import atexit
import logging
import math
import signal
import threading
import time
import warnings
from typing import Any

import numpy as np

from kpservo.geometry.se2 import CMD_OMEGA, CMD_V

log = logging.getLogger(__name__)

TARGET_NORDIC, TARGET_ST = 1, 2  # the RVR's two processors; driving lives on the ST
DID_DRIVE, CID_DRIVE_RC_SI = 0x16, 0x34


class RVRError(RuntimeError):
    """The RVR could not be reached or refused a command."""


def _import_sdk() -> Any:
    try:
        from sphero_sdk import SerialAsyncDal
        from sphero_sdk.common.commands import api_and_shell, drive, power
        from sphero_sdk.common.parameter import Parameter
        from sphero_sdk.common.sequence_number_generator import SequenceNumberGenerator
    except ImportError as e:  # pragma: no cover - exercised only where the SDK is absent
        raise RVRError(
            "sphero-sdk is not installed; install the robot extras: pip install 'kpservo[hardware]'"
        ) from e
    return type(
        "Sdk",
        (),
        dict(
            SerialAsyncDal=SerialAsyncDal,
            api_and_shell=api_and_shell,
            drive=drive,
            power=power,
            Parameter=Parameter,
            seq=SequenceNumberGenerator,
        ),
    )


def _echo(link: _SdkLink) -> None:
    probe = [0x52, 0x56, 0x52, 0x2B]  # "RVR+"
    reply = link.send(link.sdk.api_and_shell.echo(list(probe), target=TARGET_NORDIC, timeout=0))
    if reply is None or list(reply.get("data", []))[: len(probe)] != probe:
        raise RVRError(f"unexpected echo reply from the RVR: {reply!r}")


class _SdkLink:
    """The SDK's asyncio serial client on an event loop in its own thread."""

    def __init__(self, sdk: Any, port: str, baud: int, timeout_s: float) -> None:
        self.sdk = sdk
        self._timeout = timeout_s
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._dal: Any = None
        self._thread = threading.Thread(
            target=self._run, args=(port, baud), name="rvr-serial", daemon=True
        )
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RVRError(f"timed out opening the serial port {port}")
        if self._error is not None:
            self._thread.join(timeout_s)
            raise RVRError(f"cannot open the RVR serial port {port}: {self._error}") from (
                self._error
            )

    def _run(self, port: str, baud: int) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._dal = self.sdk.SerialAsyncDal(self._loop, device=port, baud=baud)
        except Exception as e:  # noqa: BLE001 - reported to the opening thread
            self._error = e
            self._ready.set()
            self._loop.close()
            return
        self._ready.set()
        try:
            self._loop.run_forever()
        finally:
            self._loop.close()

    def send(self, cmd: dict, timeout_s: float | None = None) -> dict | None:
        """Send one SDK command dict; returns the decoded response (None if none requested)."""
        timeout_s = self._timeout if timeout_s is None else timeout_s
        if cmd.get("outputs"):
            cmd = {**cmd, "timeout": timeout_s}
        fut = asyncio.run_coroutine_threadsafe(self._dal.send_command(**cmd), self._loop)
        try:
            return fut.result(timeout_s + 0.5)
        except TimeoutError as e:
            fut.cancel()
            raise RVRError(f"no response from the RVR within {timeout_s:.1f} s") from e

    def close(self) -> None:
        if not self._thread.is_alive():
            return
        try:
            asyncio.run_coroutine_threadsafe(self._dal.close(), self._loop).result(1.0)
        except Exception as e:  # noqa: BLE001 - closing must not mask the caller's exception
            log.warning("closing the RVR serial port failed: %s", e)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(2.0)


class RVRDriver:
    """The Sphero RVR+ as an :class:`~kpservo.pipeline.protocols.Actuator`.

    Use as a context manager (``with RVRDriver(port) as rvr: ...``) or call ``open()`` /
    ``close()``. Thread-safe: ``apply``/``stop`` may be called from any thread.

    Args:
        port: serial device (the Raspberry Pi's UART ``/dev/ttyS0`` in Sphero's set-up).
        baud: UART rate (115200 for the RVR).
        max_linear_m_s, max_angular_rad_s: command limits; larger commands are clipped.
        watchdog_timeout_s: stop when no command arrives within this time while moving.
        response_timeout_s: bound on every request that waits for an answer.
        wake_settle_s: pause after ``wake`` (Sphero's examples wait 2 s before driving).
        drive_mode: ``"rc_si"`` (closed-loop linear + yaw rate) or ``"raw_motors"``.
        track_width_m, raw_full_scale_m_s: tread geometry and the tread speed at raw 255,
            used only by ``"raw_motors"``.
        handle_signals: install SIGINT/SIGTERM stop handlers (main thread only).
    """

    num_inputs = 2

    def __init__(
        self,
        port: str = "/dev/ttyS0",
        *,
        baud: int = 115200,
        max_linear_m_s: float = 0.5,
        max_angular_rad_s: float = 2.0,
        watchdog_timeout_s: float = 0.5,
        response_timeout_s: float = 2.0,
        wake_settle_s: float = 2.0,
        drive_mode: str = "rc_si",
        track_width_m: float = 0.155,
        raw_full_scale_m_s: float = 1.555,
        handle_signals: bool = True,
    ) -> None:
        if drive_mode not in ("rc_si", "raw_motors"):
            raise ValueError(f"drive_mode must be 'rc_si' or 'raw_motors', got {drive_mode!r}")
        for name, val in [
            ("max_linear_m_s", max_linear_m_s),
            ("max_angular_rad_s", max_angular_rad_s),
            ("watchdog_timeout_s", watchdog_timeout_s),
            ("response_timeout_s", response_timeout_s),
            ("track_width_m", track_width_m),
            ("raw_full_scale_m_s", raw_full_scale_m_s),
        ]:
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive and finite, got {val}")
        self.port = port
        self.baud = baud
        self.max_linear_m_s = float(max_linear_m_s)
        self.max_angular_rad_s = float(max_angular_rad_s)
        self.watchdog_timeout_s = float(watchdog_timeout_s)
        self.response_timeout_s = float(response_timeout_s)
        self.wake_settle_s = float(wake_settle_s)
        self.drive_mode = drive_mode
        self.track_width_m = float(track_width_m)
        self.raw_full_scale_m_s = float(raw_full_scale_m_s)
        self.handle_signals = handle_signals
        self.watchdog_trips = 0
        self._link: _SdkLink | None = None
        self._lock = threading.RLock()  # re-entrant: a signal handler may stop mid-apply
        self._last_command_t = 0.0
        self._moving = False
        self._wd_stop = threading.Event()
        self._wd_thread: threading.Thread | None = None
        self._prev_handlers: dict[int, Any] = {}

    # -- lifecycle ------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._link is not None

    def open(self) -> RVRDriver:
        """Connect, check that the robot answers, wake it, start the watchdog."""
        if self._link is not None:
            return self
        sdk = _import_sdk()
        link = _SdkLink(sdk, self.port, self.baud, self.response_timeout_s)
        try:
            _echo(link)
            link.send(sdk.power.wake(target=TARGET_NORDIC, timeout=None))
            _echo(link)  # the robot answers in order: wake has been taken when this returns
        except RVRError as e:
            link.close()
            raise RVRError(
                f"the RVR on {self.port} did not answer ({e}); is it switched on, is the UART "
                "cable on the right pins, and is the serial console disabled?"
            ) from e
        except BaseException:
            link.close()
            raise
        self._link = link
        try:  # from here on, close() undoes whatever was set up (Ctrl-C during the settle too)
            if self.handle_signals:
                self._install_signal_handlers()
            atexit.register(self._atexit_stop)
            self._wd_stop.clear()
            self._wd_thread = threading.Thread(
                target=self._watchdog, name="rvr-watchdog", daemon=True
            )
            self._wd_thread.start()
            self.stop()
            if self.wake_settle_s > 0:
                time.sleep(self.wake_settle_s)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop the robot, stop the watchdog, restore signal handlers, close the port."""
        link = self._link
        if link is None:
            return
        try:
            self.stop()
            self.sync()  # the stop has reached the robot before the port closes
        except Exception as e:  # noqa: BLE001 - keep closing; the port may already be gone
            log.error("could not stop the RVR while closing: %s", e)
        self._wd_stop.set()
        if self._wd_thread is not None and self._wd_thread is not threading.current_thread():
            self._wd_thread.join(2.0)
        self._restore_signal_handlers()
        atexit.unregister(self._atexit_stop)
        with self._lock:
            self._link = None
        link.close()

    def __enter__(self) -> RVRDriver:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            log.warning("stopping the RVR after %s", exc_type.__name__)
        self.close()

    # -- Actuator -------------------------------------------------------------------------
    def apply(self, u: np.ndarray, dt: float = 0.0) -> None:
        """Send ``u = [v m/s, ω rad/s]`` and return at once (``dt`` is unused on hardware)."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (2,):
            self.stop()
            raise ValueError(f"u must be (2,) [linear m/s, angular rad/s], got shape {u.shape}")
        if not np.all(np.isfinite(u)):
            self.stop()
            raise ValueError(f"non-finite command {u.tolist()}; the robot was stopped")
        v, w = float(u[CMD_V]), float(u[CMD_OMEGA])
        vc = min(max(v, -self.max_linear_m_s), self.max_linear_m_s)
        wc = min(max(w, -self.max_angular_rad_s), self.max_angular_rad_s)
        if vc != v:
            warnings.warn(
                f"linear velocity {v:.3f} m/s clipped to ±{self.max_linear_m_s} m/s",
                RuntimeWarning,
                stacklevel=2,
            )
        if wc != w:
            warnings.warn(
                f"angular velocity {w:.3f} rad/s clipped to ±{self.max_angular_rad_s} rad/s",
                RuntimeWarning,
                stacklevel=2,
            )
        with self._lock:
            self._require_open()
            self._send_drive(vc, wc)
            self._last_command_t = time.monotonic()
            self._moving = vc != 0.0 or wc != 0.0

    def stop(self) -> None:
        """Command zero velocity. Safe at any time, repeatedly; a no-op when not open."""
        with self._lock:
            if self._link is None:
                return
            self._send_drive(0.0, 0.0)
            self._moving = False
            self._last_command_t = time.monotonic()

    def battery_percentage(self) -> int:
        """Usable battery charge, percent (0–100)."""
        with self._lock:
            link = self._require_open()
        reply = link.send(link.sdk.power.get_battery_percentage(target=TARGET_NORDIC, timeout=0))
        if not reply or "percentage" not in reply:
            raise RVRError(f"unexpected battery reply {reply!r}")
        return int(reply["percentage"])

    def sync(self) -> None:
        """Round trip to the robot: returns once every command sent before has arrived
        (the RVR handles packets in order). Raises RVRError on timeout."""
        with self._lock:
            link = self._require_open()
        _echo(link)

    @property
    def last_command_time(self) -> float:
        """time.monotonic() of the last command sent (0 before the first)."""
        return self._last_command_t

    # -- internals ------------------------------------------------------------------------
    def _require_open(self) -> _SdkLink:
        if self._link is None:
            raise RVRError("RVRDriver is not open; use it as a context manager or call open()")
        return self._link

    def _send_drive(self, v: float, w: float) -> None:
        link = self._require_open()
        sdk = link.sdk
        if self.drive_mode == "rc_si":
            yaw_deg_s = math.degrees(w)
            builder = getattr(sdk.drive, "drive_rc_si_units", None)
            if builder is not None:  # newer SDKs ship the builder
                cmd = builder(yaw_deg_s, v, 0, target=TARGET_ST, timeout=None)
            else:
                cmd = {
                    "did": DID_DRIVE,
                    "cid": CID_DRIVE_RC_SI,
                    "seq": sdk.seq.get_sequence_number(),
                    "target": TARGET_ST,
                    "timeout": None,
                    "inputs": [
                        sdk.Parameter(
                            name="yawAngularVelocity",
                            data_type="float",
                            index=0,
                            size=1,
                            value=yaw_deg_s,
                        ),
                        sdk.Parameter(
                            name="linearVelocity", data_type="float", index=1, size=1, value=v
                        ),
                        sdk.Parameter(name="flags", data_type="uint8_t", index=2, size=1, value=0),
                    ],
                }
        else:
            half = 0.5 * w * self.track_width_m
            speeds = []
            for tread in (v - half, v + half):
                level = round(min(abs(tread) / self.raw_full_scale_m_s, 1.0) * 255)
                speeds += [0 if level == 0 else (1 if tread > 0 else 2), level]
            cmd = sdk.drive.raw_motors(*speeds, target=TARGET_ST, timeout=None)
        link.send(cmd)

    def _watchdog(self) -> None:
        period = min(0.05, self.watchdog_timeout_s / 4)
        while not self._wd_stop.wait(period):
            with self._lock:
                if self._link is None:
                    return
                late = time.monotonic() - self._last_command_t
                if self._moving and late > self.watchdog_timeout_s:
                    log.warning("RVR watchdog: no command for %.2f s, stopping", late)
                    self.watchdog_trips += 1
                    try:
                        self.stop()
                    except Exception as e:  # noqa: BLE001 - keep watching; retry next period
                        log.error("RVR watchdog could not stop the robot: %s", e)

    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            log.info("not in the main thread: RVR signal handlers not installed")
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._prev_handlers[sig] = signal.getsignal(sig)
            signal.signal(sig, self._on_signal)

    def _restore_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig, prev in self._prev_handlers.items():
            if signal.getsignal(sig) == self._on_signal:  # leave later replacements alone
                signal.signal(sig, prev)
        self._prev_handlers.clear()

    def _on_signal(self, signum: int, frame: Any) -> None:
        try:
            self.stop()
        except Exception as e:  # noqa: BLE001 - the signal must still be delivered
            log.error("could not stop the RVR on signal %d: %s", signum, e)
        prev = self._prev_handlers.get(signum, signal.SIG_DFL)
        if callable(prev):
            prev(signum, frame)  # e.g. Python's default SIGINT handler -> KeyboardInterrupt
        elif prev == signal.SIG_DFL:
            # Termination, but as an exception so that context managers still close the port.
            raise SystemExit(128 + signum)

    def _atexit_stop(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
