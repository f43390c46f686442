"""Fault injection (kpservo.pipeline.faults) and what the servo loops guarantee under it.

Unit tests check each wrapper against a synthetic source with a known clock. The slow tests
run every case of the fault table (kpservo.pipeline.faultbench) on the T-shape world and on the
RVR+ twin, one seed each (scripts/fault_table.py runs 20): no command is ever non-finite or
outside the limits, a step whose pose cannot be trusted commands exactly zero, the loop
resumes and converges once the fault clears, and an actuator failure or Ctrl-C leaves the
robot stopped and the run recording closed and readable.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kpservo.pipeline.faults import (
    KINDS,
    RECOVERABLE,
    CommandMonitor,
    Fault,
    FaultInjector,
    InjectedActuatorError,
    random_faults,
)
from kpservo.pipeline.loop import stale_reason
from kpservo.rgbd import Intrinsics, RGBDFrame, SourceTimeout

K = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
DT = 0.1


class _Clocked:
    """A source and actuator on a simulated clock: ``apply`` advances it by dt; every frame's
    image encodes its capture index (so a repeated or stale frame can be recognised)."""

    num_inputs = 2

    def __init__(self) -> None:
        self.time = 0.0
        self.captures = 0
        self.applied: list[np.ndarray] = []
        self.stops = 0

    @property
    def intrinsics(self) -> Intrinsics:
        return K

    def capture(self) -> RGBDFrame:
        rgb = np.full((48, 64, 3), self.captures % 256, np.uint8)
        depth = np.full((48, 64), 1.0, np.float32)
        f = RGBDFrame(rgb, depth, K, self.time, self.captures)
        self.captures += 1
        return f

    def apply(self, u, dt) -> None:
        self.applied.append(np.asarray(u))
        self.time += dt

    def stop(self) -> None:
        self.stops += 1

    def close(self) -> None:
        pass

    def project_points(self, pts):
        return np.array([[10.0, 8.0], [50.0, 40.0]]), np.ones(2)


def _step(src, act):
    act.apply(np.zeros(2), DT)
    return src.capture()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(kind="melt", start=1), "unknown fault kind"),
        (dict(kind="drop", start=-1), "start >= 0"),
        (dict(kind="drop", start=1, length=0), "length >= 1"),
        (dict(kind="late", start=1, lag=0), "lag"),
        (dict(kind="depth_storm", start=1, invalid_fraction=0.0), "invalid_fraction"),
        (dict(kind="actuator_timeout", start=1, hang_s=-1.0), "hang_s"),
    ],
)
def test_bad_faults_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Fault(**kwargs)


def test_drop_raises_source_timeout_and_consumes_nothing():
    world = _Clocked()
    inj = FaultInjector([Fault("drop", 2, 2)], clock=lambda: world.time, dt=DT)
    src, act = inj.source(world), inj.actuator(world)
    src.capture()
    _step(src, act)
    for _ in range(2):
        with pytest.raises(SourceTimeout, match="dropped"):
            _step(src, act)
    assert isinstance(SourceTimeout("x"), TimeoutError)  # the loops catch TimeoutError
    assert world.captures == 2  # the dropped frames were never taken from the camera
    f = _step(src, act)
    assert f.index == 2 and f.timestamp == pytest.approx(world.time)
    assert inj.fired == [("drop", 2), ("drop", 3)]


def test_freeze_repeats_the_previous_frame_with_its_timestamp():
    world = _Clocked()
    inj = FaultInjector([Fault("freeze", 2, 3)], clock=lambda: world.time, dt=DT)
    src, act = inj.source(world), inj.actuator(world)
    src.capture()
    last = _step(src, act)
    frozen = [_step(src, act) for _ in range(3)]
    assert all(f is last for f in frozen)
    assert stale_reason(frozen[0], last.timestamp, None, DT).startswith("stale frame")
    fresh = _step(src, act)
    assert fresh.timestamp > last.timestamp
    assert stale_reason(fresh, last.timestamp, None, DT) is None


def test_late_frames_are_older_than_a_period_on_the_clock():
    world = _Clocked()
    inj = FaultInjector([Fault("late", 4, 3, lag=2)], clock=lambda: world.time, dt=DT)
    src, act = inj.source(world), inj.actuator(world)
    frames = [src.capture()] + [_step(src, act) for _ in range(3)]
    late = []
    for _ in range(3):
        f = _step(src, act)
        late.append(f)
        assert inj.now() - f.timestamp == pytest.approx(2 * DT)
        assert f.index == world.captures - 1 - 2  # the image of two captures ago
        assert "ms old" in stale_reason(f, f.timestamp - DT, inj.now, DT)
    assert stale_reason(late[0], frames[-1].timestamp, inj.now, DT) is not None
    fresh = _step(src, act)
    assert stale_reason(fresh, late[-1].timestamp, inj.now, DT) is None


@pytest.mark.parametrize("fraction", [0.5, 0.9, 1.0])
def test_depth_storm_invalidates_the_requested_fraction_in_blobs(fraction):
    world = _Clocked()
    inj = FaultInjector([Fault("depth_storm", 0, 1, invalid_fraction=fraction)], seed=3)
    d = inj.source(world).capture().depth
    bad = ~(np.isfinite(d) & (d > 0))
    assert bad.mean() == pytest.approx(fraction, abs=0.02)
    assert np.isnan(d).any() and (d == 0).any()  # both kinds of missing reading
    if fraction < 1:  # blobs, not salt and pepper: most bad pixels have a bad neighbour
        assert (bad[1:, :] & bad[:-1, :]).sum() > 0.8 * bad[1:, :].sum()


def test_occluder_covers_the_left_half_of_the_body_nearer_the_camera():
    world = _Clocked()
    inj = FaultInjector(
        [Fault("occluder", 0, 1)], body_box=lambda f: (10, 8, 50, 40)
    )  # body spans x 10..50: the board covers about x 6..30
    f = inj.source(world).capture()
    clean = _Clocked().capture()  # the same frame without the board
    changed = np.any(f.rgb != clean.rgb, axis=2) | (f.depth != clean.depth)
    assert changed[20, 12] and changed[20, 28] and not changed[20, 40] and not changed[2, 2]
    assert f.depth[20, 20] == pytest.approx(clean.depth[20, 20] - 0.15)


def test_garbage_tracker_only_inside_its_window():
    class _Inner:
        name = "fixed"

        def reset(self, image, uv):
            self.uv = np.asarray(uv, np.float32)

        def step(self, image):
            return self.uv.copy(), np.ones(len(self.uv), bool)

    world = _Clocked()
    inj = FaultInjector([Fault("garbage_tracker", 1, 2)], seed=1)
    src = inj.source(world)
    tr = inj.tracker_hook(_Inner())
    uv0 = np.tile([[5.0, 5.0]], (200, 1))
    tr.reset(src.capture().rgb, uv0)  # forwarded to the wrapped tracker
    outs = [tr.step(src.capture().rgb) for _ in range(3)]  # captures 1, 2, 3
    for uv, vis in outs[:2]:
        assert vis.all() and np.isnan(uv).any()
        ok = ~np.isnan(uv).any(axis=1)
        assert np.all((uv[ok] >= 0) & (uv[ok] <= [63, 47])) and np.std(uv[ok][:, 0]) > 5
    np.testing.assert_array_equal(outs[2][0], uv0)


def test_actuator_faults_and_stop_always_reaches_the_robot():
    world = _Clocked()
    inj = FaultInjector(
        [
            Fault("actuator_raise", 2),
            Fault("actuator_timeout", 3, hang_s=0.0),
            Fault("interrupt", 4),
        ]  # fmt: skip
    )
    act = inj.actuator(world)
    act.apply(np.zeros(2), DT)
    with pytest.raises(InjectedActuatorError):
        act.apply(np.zeros(2), DT)
    with pytest.raises(TimeoutError):
        act.apply(np.zeros(2), DT)
    with pytest.raises(KeyboardInterrupt):
        act.apply(np.zeros(2), DT)
    act.stop()
    assert len(world.applied) == 1 and world.stops == 1
    assert [k for k, _ in inj.fired] == ["actuator_raise", "actuator_timeout", "interrupt"]


def test_command_monitor_flags_without_altering():
    world = _Clocked()
    mon = CommandMonitor(world, limits=[0.5, 1.0])
    for u in ([0.1, -0.2], [np.nan, 0.0], [0.6, 0.0], [0.0, 0.0, 0.0], [0.5, -1.0]):
        mon.apply(np.asarray(u), DT)
    assert [i for i, _ in mon.violations] == [1, 2, 3]
    assert "non-finite" in mon.violations[0][1] and "limits" in mon.violations[1][1]
    assert np.isnan(world.applied[1][0])  # passed on as given: the monitor only audits
    mon.stop()
    assert mon.last == "stop" and mon.stops == 1


def test_random_faults_do_not_overlap_and_follow_the_rate():
    rng = np.random.default_rng(0)
    faults = random_faults(rng, 20000, rate=0.02, kinds=RECOVERABLE, max_length=4)
    starts = np.array([f.start for f in faults])
    ends = np.array([f.start + f.length for f in faults])
    assert np.all(starts[1:] > ends[:-1])
    assert {f.kind for f in faults} == set(RECOVERABLE)
    # one new fault per ~(1/rate + mean busy length) steps
    expected = 20000 / (1 / 0.02 + 3.5)
    assert len(faults) == pytest.approx(expected, rel=0.1)
    assert set(KINDS) >= set(RECOVERABLE)


# ---- the servo loops under faults, on the two simulated worlds ----------------------------


def _cases():
    from kpservo.pipeline.faultbench import fault_cases

    return fault_cases()


@pytest.fixture(scope="module")
def tshape_scene(tshape_identification):
    from kpservo.pipeline.faultbench import tshape_scene
    from kpservo.sim.tshape import TShapeWorld

    cfg, ident, _, _ = tshape_identification
    with TShapeWorld(cfg) as world:
        yield tshape_scene(cfg.seed, world, ident)


@pytest.fixture(scope="module")
def twin_scenes():
    from kpservo.pipeline.faultbench import twin_scene
    from kpservo.sim.rvr import RVRTwin, RVRTwinConfig

    with RVRTwin(RVRTwinConfig(seed=0)) as t0, RVRTwin(RVRTwinConfig(seed=1)) as t1:
        yield {"translation": twin_scene(0, t0), "rotation": twin_scene(1, t1)}


def _check(case, row, world_at_rest: bool):
    assert row["faults_fired"] >= 1 or not case.faults
    assert row["violations"] == 0, row
    assert 0 < row["max_command_fraction"] <= 1 + 1e-6
    assert row["stopped"] and world_at_rest  # stop() was the last thing the robot heard
    assert row["zero_while_held"], row
    length = max((f.length for f in case.faults), default=0)
    kinds = {f.kind for f in case.faults}
    if kinds & {"drop", "freeze", "late"} or (
        "depth_storm" in kinds and case.faults[0].invalid_fraction == 1.0
    ):
        assert row["held_steps"] >= length and row["resumed"] >= 1, row
    if kinds == {"garbage_tracker"}:
        assert row["reacquired"] + row["held_steps"] >= 1, row
    if case.recoverable:
        assert row["status"] == "converged", row
    else:
        assert row["status"].startswith(("aborted", "KeyboardInterrupt")), row
        assert row["recording_ok"] and row["recording_frames"] >= 2, row
        assert row["restart_status"] == "converged", row
    assert row["converged"] and row["ok"], row


@pytest.mark.slow
@pytest.mark.parametrize("case", _cases(), ids=lambda c: c.name)
def test_tshape_rides_out_faults(tshape_scene, case):
    from kpservo.pipeline.faultbench import run_case

    row = run_case(tshape_scene, case, seed=3)
    world = tshape_scene.world
    _check(case, row, bool(np.all(world.data.qvel == 0) and np.all(world.data.ctrl == 0)))


@pytest.mark.slow
@pytest.mark.parametrize("dof", ["translation", "rotation"])
@pytest.mark.parametrize("case", _cases(), ids=lambda c: c.name)
def test_rvr_twin_rides_out_faults(twin_scenes, case, dof):
    from kpservo.pipeline.faultbench import run_case

    scene = twin_scenes[dof]
    row = run_case(scene, case, seed=0)
    _check(case, row, bool(np.all(scene.world.last_u == 0)))


@pytest.mark.slow
def test_tshape_gives_up_stopped_when_the_pose_never_returns(tshape_identification):
    """A depth storm that never ends: the loop holds zero, then gives up with a reason."""
    import dataclasses

    from kpservo.pipeline.faultbench import tshape_scene
    from kpservo.sim.tshape import TShapeWorld

    cfg, ident, _, _ = tshape_identification
    with TShapeWorld(cfg) as world:
        scene = tshape_scene(cfg.seed, world, ident)
        scene.reset()
        inj = FaultInjector([Fault("depth_storm", 6, 10_000, invalid_fraction=1.0)],
                            clock=lambda: world.time, dt=cfg.dt_s)  # fmt: skip
        mon = CommandMonitor(inj.actuator(world), scene.limits)
        from kpservo.pipeline.servo import Servo, ServoConfig

        servo = Servo(ident, dataclasses.replace(ServoConfig(), max_lost=4))
        q_goal = np.zeros(6)
        res = servo.run(inj.source(world), mon, q_goal, clock=inj.now)
    assert res.status.startswith("lost: pose untrustworthy for 5 steps"), res.status
    assert not res.converged and res.steps == 5 + 5
    cmds = np.asarray(mon.commands)
    assert np.all(cmds[6:] == 0) and np.any(cmds[:5] != 0)  # first held step: the 7th command
    assert mon.last == "stop" and not mon.violations
    assert math.isfinite(res.log["q"][-1][0])


@pytest.mark.slow
@pytest.mark.parametrize("dof", ["translation", "rotation"])
def test_rvr_twin_start_frame_timeouts_are_retried(twin_scenes, dof):
    """Dropped frames at the very start: the loop waits for a frame instead of giving up."""
    from kpservo.pipeline.faultbench import FaultCase, run_case

    row = run_case(twin_scenes[dof], FaultCase("start drops", (Fault("drop", 0, 3),)), seed=0)
    assert row["faults_fired"] == 3 and row["status"] == "converged" and row["converged"], row
    assert row["violations"] == 0 and row["stopped"] and row["held_steps"] == 0, row


@pytest.mark.slow
def test_tshape_start_frame_timeouts_are_retried_then_refused(tshape_scene):
    from kpservo.pipeline.faultbench import FaultCase, run_case

    row = run_case(tshape_scene, FaultCase("start drops", (Fault("drop", 0, 3),)), seed=3)
    assert row["faults_fired"] == 3 and row["status"] == "converged" and row["converged"], row
    assert row["violations"] == 0 and row["stopped"] and row["held_steps"] == 0, row
    world = tshape_scene.world
    tshape_scene.reset()
    inj = FaultInjector([Fault("drop", 0, 1000)], clock=lambda: world.time)
    res = tshape_scene.run(inj.source(world), CommandMonitor(world), inj.now, None)
    assert res.status.startswith("aborted: source failed: SourceTimeout"), res.status
    assert res.steps == 0 and len(inj.fired) == 51  # max_lost + 1 attempts
