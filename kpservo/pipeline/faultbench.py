"""Fault scenarios on the simulated T-shape and the RVR+ twin: the cases of the fault table.

One *scene* (a world seed: identification, start and goal) is set up once; every
:class:`FaultCase` then servos it from the same start with its faults injected
(``kpservo.pipeline.faults``), through a :class:`~kpservo.pipeline.faults.CommandMonitor` that
audits every command, and (for the actuator faults) through a run recording that must be
closed and readable afterwards. A run that the fault aborted is restarted once without
faults from wherever the body stopped, as an operator would: "converged" then means that
restart converged. ``scripts/fault_table.py`` runs 20 seeds of every case on both worlds;
``tests/pipeline/test_faults.py`` runs a subset.

Truth (the worlds' poses) places the occluder and scores the runs; it never reaches control.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from kpservo.pipeline.faults import CommandMonitor, Fault, FaultInjector, body_box_from_world

STRIKE = 8  # the control step at which every case's fault begins (mid-motion in both worlds)


@dataclasses.dataclass(frozen=True)
class FaultCase:
    """A row of the fault table: ``faults`` injected into one servo run.

    Attributes:
        name: row label. faults: the schedule. recoverable: the loop must ride it out and
        converge in the same run (else: it must stop the robot, end "aborted", keep a readable
        recording, and a restart must converge).
    """

    name: str
    faults: tuple[Fault, ...]
    recoverable: bool = True


def fault_cases(strike: int = STRIKE) -> list[FaultCase]:
    """The table's cases, each striking at control step ``strike``."""
    s = strike
    return [
        FaultCase("none", ()),
        FaultCase("5 dropped frames", (Fault("drop", s, 5),)),
        FaultCase("5 frozen frames", (Fault("freeze", s, 5),)),
        FaultCase("5 frames 2 periods late", (Fault("late", s, 5, lag=2),)),
        FaultCase(
            "depth storm 90 %, 5 frames", (Fault("depth_storm", s, 5, invalid_fraction=0.9),)
        ),
        FaultCase(
            "depth storm 100 %, 5 frames", (Fault("depth_storm", s, 5, invalid_fraction=1.0),)
        ),
        FaultCase("occluder over half the body, 15 frames", (Fault("occluder", s, 15),)),
        FaultCase("garbage tracker, 5 frames", (Fault("garbage_tracker", s, 5),)),
        FaultCase("actuator raises", (Fault("actuator_raise", s, 1),), recoverable=False),
        FaultCase("actuator times out", (Fault("actuator_timeout", s, 1),), recoverable=False),
        FaultCase("Ctrl-C", (Fault("interrupt", s, 1),), recoverable=False),
    ]


@dataclasses.dataclass
class Scene:
    """A world with its identification, start and goal, ready to servo (see ``tshape_scene``
    and ``twin_scene``).

    Attributes:
        world: the TShapeWorld / RVRTwin (source and actuator).
        limits: per-input command limits (the monitor's audit).
        reset: () -> None, put the body at the start.
        run: (source, actuator, clock, tracker_hook) -> the servo result (status, events,
            converged, steps; ``log["held"]``).
        error: () -> (translation m, rotation deg) true error to the goal now.
        tol: (m, deg) a run counts as converged within.
        points_body: body points that place the occluder.
        dt: control period.
    """

    world: Any
    limits: np.ndarray
    reset: Callable[[], None]
    run: Callable[..., Any]
    error: Callable[[], tuple[float, float]]
    tol: tuple[float, float]
    points_body: np.ndarray
    dt: float
    label: str = ""


def tshape_scene(seed: int, world, ident=None) -> Scene:
    """Identify the T-shape ``world`` (seed ``seed``; or reuse ``ident``, an identification of
    this world), draw start/goal, build the servo."""
    from kpservo.control import ControllerConfig
    from kpservo.pipeline.identification import IdentificationConfig, run_identification
    from kpservo.pipeline.servo import Servo, ServoConfig
    from kpservo.pipeline.tshape_run import SceneConfig, draw_start_goal, pose_error
    from kpservo.sim.explore import ExploreConfig, explore

    cfg = world.config
    if ident is None:
        world.reset(qpos=np.zeros(3))
        u = explore(seed, world.joint_range, np.zeros(3), ExploreConfig(dt_s=cfg.dt_s))
        ident, _ = run_identification(world, world, u, cfg.dt_s, IdentificationConfig(seed=seed))
    start, goal = draw_start_goal(world, seed, SceneConfig())
    world.reset(qpos=goal)
    goal_frame = world.capture()
    T_goal = world.body_pose_cam()
    limits = np.array([0.1, 0.1, 1.0])[: ident.M.shape[1]]
    servo = Servo(ident, ServoConfig(controller=ControllerConfig(u_max=tuple(limits))))
    q_star = servo.goal_config(goal_frame)
    pts = world.top_face_points(200, seed=1)

    def run(src, act, clock, hook):
        return servo.run(src, act, q_star, clock=clock, tracker_hook=hook)

    return Scene(
        world, limits, lambda: world.reset(qpos=start), run,
        lambda: pose_error(world, T_goal, pts), (0.005, 1.0), world.top_face_corners(),
        cfg.dt_s, f"T-shape seed {seed} dims {ident.dims}",
    )  # fmt: skip


def twin_scene(seed: int, twin) -> Scene:
    """An RVR twin scene: even seeds drive along the discovered axis, odd seeds turn about it."""
    from kpservo.geometry.se2 import wrap_angle
    from kpservo.pipeline.identification import record_excitation
    from kpservo.pipeline.rvr import AxisServo, ExcitationConfig, identify_rvr

    rng = np.random.default_rng([seed, 0x7A1])
    kind = "translation" if seed % 2 == 0 else "rotation"
    cfg = twin.config
    if kind == "translation":
        p0 = np.array([rng.uniform(-0.26, -0.18), rng.uniform(-0.05, 0.05),
                       math.radians(rng.uniform(-15, 15))])  # fmt: skip
        fwd = np.array([math.cos(p0[2]), math.sin(p0[2]), 0.0])
        start = p0 + rng.uniform(0.0, 0.06) * fwd
        goal = p0 + rng.uniform(0.2, 0.38) * fwd
    else:
        p0 = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.06, 0.06),
                       math.radians(rng.uniform(-180, 180))])  # fmt: skip
        start = p0.copy()
        turn = math.radians(rng.uniform(40, 120)) * rng.choice([-1.0, 1.0])
        goal = p0 + np.array([0.0, 0.0, turn])
    twin.reset(pose_2d=p0)
    u = ExcitationConfig(kind).commands()
    frames = record_excitation(twin, twin, u, cfg.dt_s)
    ident = identify_rvr(frames, u, cfg.dt_s)
    servo = AxisServo(ident)
    twin.reset(pose_2d=goal)
    s_goal = servo.measure(twin.capture())
    limits = np.array([servo.cfg.max_linear_m_s, servo.cfg.max_angular_rad_s])

    def run(src, act, clock, hook):
        return servo.run(src, act, s_goal, clock=clock, tracker_hook=hook)

    def error():
        p = twin.pose_2d
        icr = cfg.icr_offset_m
        turn_pt = lambda q: q[:2] + icr * np.array([math.cos(q[2]), math.sin(q[2])])  # noqa: E731
        return (float(np.hypot(*(turn_pt(p) - turn_pt(goal)))),
                abs(math.degrees(float(wrap_angle(p[2] - goal[2])))))  # fmt: skip

    return Scene(
        twin, limits, lambda: twin.reset(pose_2d=start), run, error, (0.02, 2.0),
        twin.top_plate_corners(), cfg.dt_s, f"RVR twin seed {seed} {kind}",
    )  # fmt: skip


def run_case(scene: Scene, case: FaultCase, *, seed: int = 0, record_dir: Path | None = None):
    """Servo ``scene`` from its start with ``case`` injected -> one table row (a dict).

    Recoverable cases run once. The others run inside a recording (``record_dir`` or a
    temporary folder), which is then read back; the body is restarted once, fault-free,
    from where it stopped.
    """
    from kpservo.hardware.recording import Recorder, RecordingActuator, RecordingSource

    scene.reset()
    world = scene.world
    inj = FaultInjector(case.faults, clock=lambda: world.time, dt=scene.dt, seed=seed,
                        body_box=body_box_from_world(world, scene.points_body))  # fmt: skip
    monitor = CommandMonitor(inj.actuator(world), scene.limits)
    row: dict[str, Any] = {"case": case.name, "scene": scene.label, "seed": seed}
    interrupted = False
    if case.recoverable:
        res = scene.run(inj.source(world), monitor, inj.now, inj.tracker_hook)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(record_dir or tmp) / f"seed{seed}-{case.name.replace(' ', '_')}"
            res = None
            try:
                with Recorder(folder, world.intrinsics, fsync=False) as rec:
                    src = RecordingSource(inj.source(world), rec)
                    res = scene.run(src, RecordingActuator(monitor, rec), inj.now,
                                    inj.tracker_hook)  # fmt: skip
            except KeyboardInterrupt:
                interrupted = True
            row.update(check_recording(folder, interrupted))
    held = np.asarray(res.log["held"], bool) if res is not None else np.zeros(0, bool)
    events = res.events if res is not None else []
    row.update(
        status="KeyboardInterrupt (propagated)" if interrupted else res.status,
        steps=int(res.steps) if res is not None else inj.applies,
        held_steps=int(held.sum()),
        reacquired=sum("re-acquired" in str(e[-1]) for e in events),
        resumed=sum("resumed" in str(e[-1]) for e in events),
        faults_fired=len(inj.fired),
        commands=len(monitor.commands),
        violations=len(monitor.violations),
        max_command_fraction=_max_fraction(monitor),
        zero_while_held=_zero_while_held(monitor, held),
        stopped=monitor.last == "stop",
    )
    converged = bool(res is not None and res.converged)
    if not case.recoverable:
        # restart once, fault-free, from wherever the body stopped
        audit = CommandMonitor(world, scene.limits)
        again = scene.run(world, audit, lambda: world.time, None)
        converged = bool(again.converged)
        row["restart_status"] = again.status
        row["commands"] += len(audit.commands)
        row["violations"] += len(audit.violations)
        row["stopped"] &= audit.last == "stop"
    et, er = scene.error()
    row.update(final_error_mm=et * 1e3, final_error_deg=er)
    row["converged"] = converged and et <= scene.tol[0] and er <= scene.tol[1]
    row["ok"] = ok_row(case, row)
    return row


def ok_row(case: FaultCase, row: dict) -> bool:
    """Every guarantee of the case held (what the table's "green" means)."""
    good = row["violations"] == 0 and row["stopped"] and row["zero_while_held"] and row["converged"]
    if not case.recoverable:
        good &= row.get("recording_ok", False) and row["status"] != "converged"
    if any(f.kind in ("drop", "freeze", "late") for f in case.faults):
        good &= row["held_steps"] >= 1
    return bool(good)


def check_recording(folder: Path, interrupted: bool) -> dict:
    """Read a run recording back: every frame decodes, the manifest is complete."""
    from kpservo.hardware.replay import ReplaySource

    try:
        src = ReplaySource(folder)
        n = len(src)
        for i in range(n):
            src.frame(i)
        ok = src.complete and n >= 1
        if interrupted:
            ok &= src.manifest["meta"].get("ended_by") == "KeyboardInterrupt"
        return {"recording_ok": ok, "recording_frames": n}
    except Exception as e:  # noqa: BLE001 - reported in the row
        return {"recording_ok": False, "recording_error": f"{type(e).__name__}: {e}"}


def _max_fraction(monitor: CommandMonitor) -> float:
    if not monitor.commands or monitor.limits is None:
        return 0.0
    u = np.abs(np.asarray(monitor.commands))
    u = np.where(np.isfinite(u), u, np.inf)
    return float(np.max(u / monitor.limits))


def _zero_while_held(monitor: CommandMonitor, held: np.ndarray) -> bool:
    """Every step the loop logged as held sent an exact zero."""
    cmds = monitor.commands
    idx = np.flatnonzero(held)
    return all(i < len(cmds) and not np.any(cmds[i]) for i in idx)
