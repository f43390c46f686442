"""The real sphero-sdk client, through RVRDriver, against the emulated RVR on a pseudo-terminal."""

from __future__ import annotations

import math
import signal
import time
import warnings

import numpy as np
import pytest

pytest.importorskip("sphero_sdk")

from kpservo.hardware.rvr import RVRDriver, RVRError  # noqa: E402
from kpservo.hardware.rvr_emulator import DRIVE_COMMANDS, EmulatedRVR, is_zero_drive  # noqa: E402
from kpservo.pipeline.protocols import Actuator  # noqa: E402

FAST = dict(wake_settle_s=0.0, response_timeout_s=1.0)


@pytest.fixture
def emu():
    with EmulatedRVR(command_timeout_s=None) as e:
        yield e


def _drive_for(rvr: RVRDriver, u, seconds: float, rate_hz: float = 50.0) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        rvr.apply(np.asarray(u, dtype=float), 1.0 / rate_hz)
        time.sleep(1.0 / rate_hz)


def _moving_interval(emu: EmulatedRVR) -> tuple[float, float]:
    """Arrival times of the first non-zero drive and of the first zero drive after it."""

    def find():
        drives = emu.commands_named(*DRIVE_COMMANDS)
        first = next((c for c in drives if not is_zero_drive(c)), None)
        if first is None:
            return None
        stop = next((c for c in drives if c.t > first.t and is_zero_drive(c)), None)
        return None if stop is None else (first.t, stop.t)

    assert emu.wait_for(lambda e: find() is not None, 2.0), "the emulator never saw drive + stop"
    return find()


def test_driver_is_an_actuator(emu):
    with RVRDriver(emu.port, **FAST) as rvr:
        assert isinstance(rvr, Actuator)
        assert rvr.num_inputs == 2


def test_wake_echo_and_battery(emu):
    emu.battery_percentage = 63
    with RVRDriver(emu.port, **FAST) as rvr:
        assert emu.state().awake
        assert rvr.battery_percentage() == 63
    names = [c.name for c in emu.commands]
    assert names[:3] == ["echo", "wake", "echo"]
    seqs = [c.seq for c in emu.commands]
    assert len(set(seqs)) == len(seqs), "the SDK numbers every packet"


@pytest.mark.parametrize("drive_mode", ["rc_si", "raw_motors"])
def test_drive_forward_advances_along_heading(emu, drive_mode):
    v = 0.2
    with RVRDriver(emu.port, drive_mode=drive_mode, **FAST) as rvr:
        _drive_for(rvr, [v, 0.0], 0.5)
        rvr.stop()
    t0, t1 = _moving_interval(emu)
    s = emu.state()
    # Exact against the emulator's own timing of what it received ...
    assert s.x == pytest.approx(v * (t1 - t0), abs=2e-3)
    assert abs(s.y) < 1e-9 and abs(s.heading) < 1e-9
    # ... and loosely against what the loop intended (scheduling on a shared machine).
    assert 0.6 * v * 0.5 < s.x < 1.6 * v * 0.5
    assert s.v_left == s.v_right == 0.0


def test_turn_left_is_positive_heading(emu):
    w = 1.0
    with RVRDriver(emu.port, **FAST) as rvr:
        _drive_for(rvr, [0.0, w], 0.4)
        rvr.stop()
        t0, t1 = _moving_interval(emu)
        s = emu.state()
        assert s.heading == pytest.approx(w * (t1 - t0), abs=5e-3)
        assert s.heading > 0
        assert math.hypot(s.x, s.y) < 1e-9, "turning in place does not translate"
        _drive_for(rvr, [0.0, -w], 0.2)
        rvr.stop()
    assert emu.state().heading < s.heading


def test_watchdog_stops_when_commands_cease(emu):
    with RVRDriver(emu.port, watchdog_timeout_s=0.2, **FAST) as rvr:
        rvr.apply(np.array([0.3, 0.0]), 0.1)
        assert emu.wait_for(lambda e: e.state().linear > 0, 1.0)
        assert emu.wait_for(lambda e: e.state().linear == 0.0, 2.0), "watchdog never stopped"
        t0, t1 = _moving_interval(emu)
        assert t1 - t0 > 0.15, "stopped well before the timeout"
        assert rvr.watchdog_trips == 1
        x_stopped = emu.state().x
        assert x_stopped == pytest.approx(0.3 * (t1 - t0), abs=1e-3)
        time.sleep(0.1)
        assert emu.state().x == x_stopped


def test_exception_in_loop_stops_robot(emu):
    with pytest.raises(ZeroDivisionError):
        with RVRDriver(emu.port, watchdog_timeout_s=5.0, **FAST) as rvr:
            rvr.apply(np.array([0.3, 0.5]), 0.1)
            assert emu.wait_for(lambda e: e.state().linear > 0, 1.0)
            _ = 1 / 0
    assert emu.wait_for(lambda e: e.state().linear == 0.0, 1.0)
    assert is_zero_drive(emu.commands_named(*DRIVE_COMMANDS)[-1])
    assert rvr.watchdog_trips == 0, "the stop came from the context manager, not the watchdog"


def test_sigint_stops_robot_and_restores_handler(emu):
    # A process started in the background (CI, nohup) inherits SIGINT as ignored; the driver
    # passes the signal on to the handler it found, so install Python's default one here.
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _sigint_case(emu)
    finally:
        signal.signal(signal.SIGINT, outer)


def _sigint_case(emu):
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with RVRDriver(emu.port, watchdog_timeout_s=5.0, **FAST) as rvr:
            assert signal.getsignal(signal.SIGINT) != before
            rvr.apply(np.array([0.2, 0.0]), 0.1)
            assert emu.wait_for(lambda e: e.state().linear > 0, 1.0)
            signal.raise_signal(signal.SIGINT)
            time.sleep(1.0)  # not reached: the handler raises KeyboardInterrupt
    assert signal.getsignal(signal.SIGINT) == before
    assert emu.wait_for(lambda e: e.state().linear == 0.0, 1.0)


def test_limits_clip_with_warning(emu):
    with RVRDriver(emu.port, max_linear_m_s=0.3, max_angular_rad_s=1.0, **FAST) as rvr:
        with pytest.warns(RuntimeWarning, match="clipped"):
            rvr.apply(np.array([5.0, -3.0]), 0.1)
        assert emu.wait_for(lambda e: e.state().linear > 0, 1.0)
        cmd = emu.commands_named("drive_rc_si_units")[-1]
        assert cmd.args["linear_velocity"] == pytest.approx(0.3)
        assert cmd.args["yaw_angular_velocity"] == pytest.approx(math.degrees(-1.0), rel=1e-6)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            rvr.apply(np.array([0.1, 0.2]), 0.1)  # within limits: no warning


def test_bad_commands_stop_and_raise(emu):
    with RVRDriver(emu.port, **FAST) as rvr:
        rvr.apply(np.array([0.2, 0.0]), 0.1)
        with pytest.raises(ValueError, match="non-finite"):
            rvr.apply(np.array([np.nan, 0.0]), 0.1)
        rvr.sync()
        assert is_zero_drive(emu.commands_named(*DRIVE_COMMANDS)[-1])
        with pytest.raises(ValueError, match="shape"):
            rvr.apply(np.zeros(3), 0.1)


def test_apply_when_closed_raises_and_stop_is_safe(emu):
    rvr = RVRDriver(emu.port, **FAST)
    rvr.stop()  # no-op before open
    with pytest.raises(RVRError, match="not open"):
        rvr.apply(np.zeros(2), 0.1)
    rvr.open()
    rvr.stop()
    rvr.stop()
    rvr.close()
    rvr.close()
    rvr.stop()


def test_no_robot_on_port_is_a_clear_error(tmp_path):
    with pytest.raises(RVRError, match="cannot open"):
        RVRDriver(str(tmp_path / "ttyNOPE"), **FAST).open()


def test_silent_port_is_a_clear_error():
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        with pytest.raises(RVRError, match="did not answer"):
            RVRDriver(os.ttyname(slave), wake_settle_s=0.0, response_timeout_s=0.3).open()
    finally:
        os.close(master)
        os.close(slave)
