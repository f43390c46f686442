"""The run script's modes (paper Section III-B): record a translation or rotation sequence,
identify the active DoF from a recording or live, servo one DoF to a goal; and the main that
runs one of them with its devices and writes ``result.json``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import sys
import warnings
from pathlib import Path

from kpservo.pipeline.rvr.run.devices import Devices, estop_listener, frame_clock, safe_actuator
from kpservo.pipeline.rvr.run.settings import (
    EXIT_DEVICE,
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    EXIT_STOPPED,
    EXIT_USAGE,
    UsageError,
    parse_pose,
    plain_fields,
    safety_caps,
    servo_config,
)


def run_folder(a: argparse.Namespace) -> Path:
    name = a.name or f"{a.mode}-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    path = a.out / name
    n = 1
    while path.exists():
        path = a.out / f"{name}-{n}"
        n += 1
    path.mkdir(parents=True)
    return path


def _sim_pose(dev: Devices, a) -> list[float] | None:
    if dev.twin is None:
        return None
    return [float(v) for v in dev.twin.pose_2d]


def _start_twin(dev: Devices, a, default: list[float]) -> None:
    if dev.twin is not None:
        import numpy as np

        pose = parse_pose(a.sim_start) if a.sim_start else default
        dev.twin.reset(pose_2d=np.asarray(pose, np.float64), seed=a.seed or 0)


def do_record(a, dev: Devices, run: Path, kind: str, estop) -> dict:
    import numpy as np

    from kpservo.pipeline.rvr import ExcitationConfig, record_sequence_folder

    exc = ExcitationConfig(kind=kind, steps=a.steps, linear_m_s=a.speed, turns=a.turns,
                           dt_s=dev.dt, reverse=a.reverse)  # fmt: skip
    u = exc.commands()
    if kind == "translation":
        half = 0.5 * exc.num_steps * dev.dt * a.speed * (-1 if a.reverse else 1)
        _start_twin(dev, a, [-half, 0.0, 0.0])
    else:
        _start_twin(dev, a, [0.0, 0.0, 0.0])
    act = safe_actuator(a, dev, estop)
    twin = dev.twin
    meta = {"kind": kind, "mode": a.mode, "robot": a.robot, "camera": a.camera,
            "command": u[0].tolist(), "steps": exc.num_steps,
            "sim_start_pose_2d": _sim_pose(dev, a)}  # fmt: skip
    after = (lambda k: {"pose_2d": twin.pose_2d.tolist()}) if twin is not None else None
    frames = record_sequence_folder(dev.camera, act, u, dev.dt, run / "recording", meta=meta,
                             after_frame=after, fsync=not a.fast_recording,
                             still_frames=a.still_frames)  # fmt: skip
    out = {"kind": kind, "frames": len(frames), "commands": u.tolist()[:1], "dt_s": dev.dt,
           "recording": str(run / "recording")}  # fmt: skip
    if twin is not None:
        out["sim_final_pose_2d"] = [float(v) for v in twin.pose_2d]
        out["sim_start_pose_2d"] = meta["sim_start_pose_2d"]
        out["sim_travel_m"] = float(np.hypot(*(twin.pose_2d[:2] - np.asarray(
            meta["sim_start_pose_2d"][:2]))))  # fmt: skip
    return out


def do_identify(a, dev: Devices, run: Path, estop) -> dict:
    import numpy as np

    from kpservo.pipeline.rvr import AxisModel, identify_rvr, load_sequence

    if a.camera.startswith("replay:"):
        src = Path(a.camera[len("replay:") :])
        frames, commands, meta = load_sequence(src)
        dt = float(meta.get("dt_s", dev.dt))
        source = {"recording": str(src)}
    else:
        rec = do_record(a, dev, run, a.kind, estop)
        frames, commands, meta = load_sequence(run / "recording")
        dt = dev.dt
        source = {"recording": rec["recording"]}
    ident = identify_rvr(frames, commands, dt)
    path = ident.save(run / "identification.npz")
    space = ident.space
    sv_t = np.asarray(space.singular_values_t, float)
    sv_r = np.asarray(space.singular_values_r, float)
    summary = {
        **source,
        "identification": str(path),
        "kind": ident.fit["kind"],
        "dims": {"d_t": space.d_t, "d_r": space.d_r},
        "sigma_ratio_t": float(sv_t[0] / max(sv_t[1], 1e-30)),
        "sigma_ratio_r": float(sv_r[0] / max(sv_r[1], 1e-30)),
        "singular_values_t_m": sv_t.tolist(),
        "singular_values_r_rad": sv_r.tolist(),
        "M": np.asarray(ident.M).tolist(),
        "fit": ident.fit,
        "dt_s": dt,
        # The twin's pose at I_0 (when the recording is the twin's): servo truth needs it.
        "sim_reference_pose_2d": (meta.get("per_frame") or [{}])[0].get("pose_2d"),
    }
    try:
        summary["axis"] = AxisModel.from_identification(ident).to_dict()
    except ValueError as e:
        summary["axis_error"] = str(e)
    (run / "identification.json").write_text(json.dumps(summary, indent=1))
    return summary


def do_servo(a, dev: Devices, run: Path, estop) -> dict:
    import dataclasses

    import numpy as np

    from kpservo.hardware.recording import Recorder, RecordingActuator, RecordingSource
    from kpservo.pipeline.identification import Identification
    from kpservo.pipeline.rvr import AxisServo

    ident = Identification.load(a.ident)
    side = a.ident.with_suffix(".json")
    info = json.loads(side.read_text()) if side.is_file() else {}
    ref_pose = info.get("sim_reference_pose_2d")
    _start_twin(dev, a, list(ref_pose) if ref_pose else [0.0, 0.0, 0.0])
    cfg, notes = servo_config(a)
    servo = AxisServo(ident, cfg)
    dof = servo.axis.dof
    goal = float(a.goal) if dof == "translation" else math.radians(a.goal)
    twin = dev.twin
    truth = None
    if twin is not None and ref_pose is not None:
        import jax.numpy as jnp

        keep = twin.pose_2d
        twin.set_pose_2d(np.asarray(ref_pose))
        T_ref = twin.body_pose_cam()
        twin.set_pose_2d(keep)

        def truth():
            D = twin.relative_pose(twin.body_pose_cam(), T_ref)
            q = np.asarray(ident.space.to_config(jnp.asarray(D.R, jnp.float32),
                                                 jnp.asarray(D.t, jnp.float32)))  # fmt: skip
            return {"s": float(np.sign(servo.axis.gain) * q[servo.axis.slot])}

    rec = Recorder(run / "recording", dev.camera.intrinsics, fsync=not a.fast_recording,
                   meta={"mode": "servo", "robot": a.robot, "camera": a.camera, "dof": dof,
                         "goal": goal, "relative": a.relative, "ident": str(a.ident),
                         "sim_start_pose_2d": _sim_pose(dev, a)})  # fmt: skip
    act = RecordingActuator(safe_actuator(a, dev, estop), rec)
    src = RecordingSource(dev.camera, rec)
    ended = None
    try:
        res = servo.run(src, act, goal, relative=a.relative, truth=truth, clock=frame_clock(dev))
    except BaseException as e:
        ended = type(e).__name__
        raise
    finally:
        rec.close(**({"ended_by": ended} if ended else {}))
    unit = (lambda x: x) if dof == "translation" else math.degrees
    out = {
        "dof": dof,
        "status": res.status,
        "converged": res.converged,
        "steps": res.steps,
        "unit": "m" if dof == "translation" else "deg",
        "start": unit(res.start),
        "goal": unit(res.goal),
        "final_estimate": unit(float(res.log["s"][-1])) if len(res.log["s"]) else None,
        "median_step_compute_s": float(np.median(res.log["step_s"])) if len(res.log["s"]) else None,
        "recording": str(run / "recording"),
        "controller": {k: getattr(cfg, k) for k in plain_fields(type(cfg))},
        "estimator": dataclasses.asdict(cfg.tracking.estimator),
        "safety_caps": safety_caps(a),
        "notes": notes,
    }
    if truth is not None:
        s_true = truth()["s"]
        err = s_true - res.goal
        if dof == "rotation":
            from kpservo.geometry.se2 import wrap_angle

            err = float(wrap_angle(err))
        out["true_final"] = unit(s_true)
        out["true_error"] = unit(err)
        out["sim_final_pose_2d"] = [float(v) for v in twin.pose_2d]
    return out


def run_mode(a: argparse.Namespace) -> int:
    """Run the mode ``a`` names (its arguments already passed ``check_args``): open the
    devices, run, write OUT/<run>/result.json and print it -> the exit status (0 done, 1 servo
    did not converge, 2 bad arguments, 3 stopped by the e-stop or a safety limit, 4 device or
    recording error)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from kpservo.hardware.oakd import OakDError
    from kpservo.hardware.replay import RecordingError
    from kpservo.hardware.rvr import RVRError
    from kpservo.hardware.safety import EStop, SafetyStop

    warnings.simplefilter("default", RuntimeWarning)
    run = run_folder(a)
    estop = EStop()
    result: dict = {"mode": a.mode, "robot": a.robot, "camera": a.camera, "run": str(run)}
    code = EXIT_OK
    try:
        with estop_listener(a, estop), Devices(a) as dev:
            if a.mode.startswith("record"):
                result.update(do_record(a, dev, run, a.mode.split("-")[1], estop))
            elif a.mode == "identify":
                result.update(do_identify(a, dev, run, estop))
            else:
                result.update(do_servo(a, dev, run, estop))
                code = EXIT_OK if result["converged"] else EXIT_NOT_CONVERGED
    except SafetyStop as e:
        result.update(status="stopped", reason=e.reason)
        code = EXIT_STOPPED
    except KeyboardInterrupt:
        result.update(status="stopped", reason="Ctrl-C")
        code = EXIT_STOPPED
    except (OakDError, RVRError, RecordingError, FileNotFoundError) as e:
        result.update(status="error", reason=f"{type(e).__name__}: {e}")
        code = EXIT_DEVICE
    except UsageError as e:
        result.update(status="error", reason=str(e))
        code = EXIT_USAGE
    except ValueError as e:  # identification found too little (no motion, no texture, ...)
        result.update(status="error", reason=f"{type(e).__name__}: {e}")
        code = EXIT_DEVICE
    result.setdefault("status", "done")
    result["exit_code"] = code
    (run / "result.json").write_text(json.dumps(result, indent=1, default=str))
    stream = sys.stdout if code in (EXIT_OK, EXIT_NOT_CONVERGED) else sys.stderr
    print(json.dumps(result, default=str), file=stream)
    return code
