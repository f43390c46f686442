"""Run the Sphero RVR+ under the OAK-D (or their MuJoCo twin): record, identify, servo.

    python scripts/rvr_run.py record-translation --robot rvr --camera oakd --port /dev/ttyS0
    python scripts/rvr_run.py record-rotation    --robot sim --camera sim
    python scripts/rvr_run.py identify --camera replay:runs/rvr/record-rotation-.../recording
    python scripts/rvr_run.py identify --robot sim --camera sim --kind translation   # live
    python scripts/rvr_run.py servo --ident runs/rvr/identify-.../identification.npz --goal 0.2
    python scripts/rvr_run.py servo --ident ROT.npz --goal 90 --relative             # degrees

Modes (paper Section III-B):
  record-translation  straight at constant v for T = 16 steps (--steps, --speed)
  record-rotation     turn in place at constant ω, slightly more than one turn over T = 36
  identify            discover the active DoF from a recording (--camera replay:PATH) or live
                      (records first); writes identification.npz + identification.json
  servo               1-DoF PD on the scalar configuration through the fitted M: drive to
                      --goal metres along the translation axis (positive forward), or turn to
                      --goal degrees about the rotation axis (positive counter-clockwise), from
                      the identification's reference pose (--relative: from the start)

Every run writes OUT/<mode>-<time>/ with recording/ (kpservo.hardware.recording: frames,
commands, manifest; crash-safe) and result.json. Safety: velocity caps, a maximum duration and,
on the twin, a workspace check (the robot must stay in view) in front of the robot's own limits
and watchdog; an e-stop ('q', space or Ctrl-C) stops the robot and closes the recording.
Defaults of the devices and limits: conf/hardware/*.yaml.

Exit status: 0 done (servo: converged), 1 servo did not converge, 2 bad arguments,
3 stopped by the e-stop or a safety limit, 4 device or recording error.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import math
import os
import sys
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # conf/hardware/ lies beside scripts/

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_USAGE, EXIT_STOPPED, EXIT_DEVICE = 0, 1, 2, 3, 4
MODES = ("record-translation", "record-rotation", "identify", "servo")


class UsageError(ValueError):
    """A bad combination of arguments (exit status 2)."""


def _yaml_path(name: str) -> Path:
    return REPO / "conf" / "hardware" / f"{name}.yaml"


def _load_yaml(name: str) -> dict:
    import yaml

    path = _yaml_path(name)
    if not path.is_file():
        raise UsageError(f"missing default config {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise UsageError(f"{path}: not valid YAML: {e}") from e
    if data is not None and not isinstance(data, dict):
        raise UsageError(f"{path}: expected a mapping of settings, got {type(data).__name__}")
    return data or {}


# The settings each conf/hardware file must hold, with their types (checked at start-up).
SCHEMAS: dict[str, dict[str, type]] = {
    "limits": {"max_linear_m_s": float, "max_angular_rad_s": float, "max_duration_s": float},
    "oakd": {"width": int, "height": int, "fps": float, "preset": str, "timeout_s": float,
             "ir_projector": float},
    "rvr": {"port": str, "baud": int, "max_linear_m_s": float, "max_angular_rad_s": float,
            "watchdog_timeout_s": float, "response_timeout_s": float, "wake_settle_s": float,
            "drive_mode": str},
    "sim": {"seed": int, "width": int, "height": int, "velocity_noise_rel": float,
            "track_asymmetry": float, "slip": float, "workspace_margin_px": float},
}  # fmt: skip


def _conf(name: str) -> dict:
    """conf/hardware/<name>.yaml, every key known, present and of its type (UsageError naming
    the file and the key otherwise); values converted (int -> float where a float is due)."""
    raw = _load_yaml(name)
    schema, path = SCHEMAS[name], _yaml_path(name)
    unknown = sorted(set(raw) - set(schema))
    if unknown:
        raise UsageError(f"{path}: unknown key(s) {unknown}; known: {sorted(schema)}")
    out = {}
    for key, typ in schema.items():
        if key not in raw:
            raise UsageError(f"{path}: missing key {key!r}")
        v = raw[key]
        if typ is float and isinstance(v, int | float) and not isinstance(v, bool):
            out[key] = float(v)
        elif typ is int and isinstance(v, int) and not isinstance(v, bool):
            out[key] = v
        elif typ is str and isinstance(v, str):
            out[key] = v
        else:
            want = {float: "a number", int: "an integer", str: "a string"}[typ]
            raise UsageError(f"{path}: {key} must be {want}, got {v!r}")
    return out


# Controller and estimator settings, named as in the apps (conf/controller/, the apps'
# estimator group): a YAML file (--config) with these sections and --set SECTION.KEY=VALUE
# overrides on top. Each section maps onto one config class; its __post_init__ checks values.
SETTINGS_SECTIONS = ("controller", "estimator", "tracking")


def _settings_classes() -> dict:
    from kpservo.pipeline.estimate import PoseEstimatorConfig
    from kpservo.pipeline.rvr import AxisServoConfig, TrackingConfig

    return {"controller": AxisServoConfig, "estimator": PoseEstimatorConfig,
            "tracking": TrackingConfig}  # fmt: skip


def _plain_fields(cls) -> dict:
    """Field name -> default of a config class's plain (non-nested) fields."""
    import dataclasses

    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING and not dataclasses.is_dataclass(f.default):
            out[f.name] = f.default
    return out


def _typed(where: str, value, default):
    """value checked against the type of the field's default (an int may stand for a float;
    null only where the default is None, which marks an optional number)."""
    if value is None:
        if default is not None:
            raise UsageError(f"{where} may not be null")
        return None
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if default is None or (isinstance(default, float) and not isinstance(default, bool)):
        if not number:
            raise UsageError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise UsageError(f"{where} must be finite, got {value}")
        return float(value)
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = number and isinstance(value, int)
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise UsageError(f"{where} must be {type(default).__name__}, got {value!r}")
    return value


def settings(a: argparse.Namespace) -> dict[str, dict]:
    """The --config file's sections with the --set overrides applied: {section: {key: value}},
    every key known and of its field's type (UsageError naming the key otherwise)."""
    import yaml

    raw: dict[str, dict] = {name: {} for name in SETTINGS_SECTIONS}
    if a.config is not None:
        if not a.config.is_file():
            raise UsageError(f"--config {a.config}: no such file")
        try:
            data = yaml.safe_load(a.config.read_text()) or {}
        except yaml.YAMLError as e:
            raise UsageError(f"--config {a.config}: not valid YAML: {e}") from e
        if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
            raise UsageError(f"--config {a.config}: expected sections {SETTINGS_SECTIONS}")
        for name, section in data.items():
            if name not in raw:
                raise UsageError(f"--config {a.config}: unknown section {name!r}; "
                                 f"known: {list(SETTINGS_SECTIONS)}")  # fmt: skip
            raw[name].update(section)
    for item in a.set:
        key, eq, text = item.partition("=")
        name, dot, field = key.partition(".")
        if not (eq and dot and field) or name not in raw:
            raise UsageError(f"--set {item!r}: expected SECTION.KEY=VALUE with SECTION one of "
                             f"{list(SETTINGS_SECTIONS)}")  # fmt: skip
        raw[name][field] = yaml.safe_load(text)
    classes = _settings_classes()
    out = {}
    for name, section in raw.items():
        known = _plain_fields(classes[name])
        unknown = sorted(set(section) - set(known))
        if unknown:
            raise UsageError(f"{name}: unknown setting(s) {unknown}; known: {sorted(known)}")
        out[name] = {k: _typed(f"{name}.{k}", v, known[k]) for k, v in section.items()}
    return out


def servo_config(a: argparse.Namespace):
    """-> (AxisServoConfig of this run, notes): its defaults, the settings, --matcher and
    --max-steps. The servo's own command limits (controller.max_linear_m_s/max_angular_rad_s)
    may not exceed the safety caps in front of the robot (conf/hardware/limits.yaml or --max-*):
    set above a cap explicitly, they are refused by name; a default above a lowered cap is
    lowered to it, with a warning that the run's result.json keeps in ``notes``."""
    import dataclasses

    from kpservo.pipeline.estimate import REALTIME_ESTIMATOR
    from kpservo.pipeline.rvr import AxisServoConfig, TrackingConfig

    st = settings(a)
    try:
        est = dataclasses.replace(REALTIME_ESTIMATOR, **st["estimator"])
        tracking = TrackingConfig(**{"matcher": a.matcher, **st["tracking"]}, estimator=est)
        cfg = AxisServoConfig(**{"max_steps": a.max_steps, **st["controller"]},
                              tracking=tracking)  # fmt: skip
    except (TypeError, ValueError) as e:
        raise UsageError(f"settings: {e}") from e
    caps, notes = safety_caps(a), []
    for name in ("max_linear_m_s", "max_angular_rad_s"):
        value, cap = getattr(cfg, name), caps[name]
        if value <= cap:
            continue
        if name in st["controller"]:
            raise UsageError(
                f"controller.{name}={value} exceeds the safety cap {cap} (conf/hardware/"
                f"limits.yaml or --{name[:-6].replace('_', '-')}): lower one or raise the other"
            )
        notes.append(f"servo limit {name} lowered from its default {value} to the safety cap {cap}")
        warnings.warn(notes[-1], RuntimeWarning, stacklevel=2)
        cfg = dataclasses.replace(cfg, **{name: cap})
    return cfg, notes


def safety_caps(a: argparse.Namespace) -> dict[str, float]:
    """The SafeActuator's caps: conf/hardware/limits.yaml unless --max-* overrides. With the
    real robot they may not exceed its driver limits (conf/hardware/rvr.yaml): refused by name."""
    c = _conf("limits")
    caps = {
        "max_linear_m_s": c["max_linear_m_s"] if a.max_linear is None else a.max_linear,
        "max_angular_rad_s": c["max_angular_rad_s"] if a.max_angular is None else a.max_angular,
        "max_duration_s": c["max_duration_s"] if a.max_duration is None else a.max_duration,
    }
    if a.robot == "rvr":
        robot = _conf("rvr")
        for name in ("max_linear_m_s", "max_angular_rad_s"):
            if caps[name] > robot[name]:
                raise UsageError(
                    f"safety cap {name}={caps[name]} exceeds the robot's limit {robot[name]} "
                    "(conf/hardware/rvr.yaml)"
                )
    return caps


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("mode", choices=MODES)
    p.add_argument("--robot", choices=("rvr", "sim"), default="sim")
    p.add_argument("--camera", default="sim", help="oakd | sim | replay:PATH")
    p.add_argument("--port", default=None, help="RVR serial device (conf/hardware/rvr.yaml)")
    p.add_argument("--fps", type=float, default=None, help="camera rate; control dt = 1/fps")
    p.add_argument("--out", type=Path, default=Path("runs/rvr"), help="output root folder")
    p.add_argument("--name", default=None, help="run folder name (default: MODE-TIME)")
    p.add_argument("--kind", choices=("translation", "rotation"), default=None,
                   help="identify live: which sequence to record first")  # fmt: skip
    p.add_argument("--steps", type=int, default=None, help="T (default 16 / 36)")
    p.add_argument("--still-frames", type=int, default=30,
                   help="frames of the still robot before the excitation, averaged into I_0's "
                   "depth (the reference of every pose; 30 = 3 s at 10 Hz)")  # fmt: skip
    p.add_argument("--speed", type=float, default=0.3, help="translation speed, m/s")
    p.add_argument("--turns", type=float, default=1.05, help="rotation: turns over T")
    p.add_argument("--reverse", action="store_true", help="drive backwards / turn clockwise")
    p.add_argument("--ident", type=Path, default=None, help="servo: identification.npz")
    p.add_argument("--goal", type=float, default=None, help="servo goal: metres or degrees")
    p.add_argument("--relative", action="store_true", help="servo goal relative to the start")
    p.add_argument("--max-steps", type=int, default=200, help="servo step limit")
    p.add_argument("--matcher", default="sift", help="servo acquisition matcher")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML with controller:, estimator:, tracking: sections (servo)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one setting, e.g. --set controller.kp=0.3 (repeatable)",
    )
    p.add_argument("--max-linear", type=float, default=None, help="cap on |v|, m/s")
    p.add_argument("--max-angular", type=float, default=None, help="cap on |ω|, rad/s")
    p.add_argument("--max-duration", type=float, default=None, help="run time limit, s")
    p.add_argument("--sim-start", default=None, help="twin start pose 'x,y,deg' (metres)")
    p.add_argument("--sim-size", default=None, help="twin image size 'WxH' (default 640x400)")
    p.add_argument("--seed", type=int, default=None, help="twin seed (textures, noise)")
    p.add_argument("--no-estop-key", action="store_true", help="do not read stdin for e-stop")
    p.add_argument("--fast-recording", action="store_true",
                   help="no fsync (throw-away recordings, e.g. tests)")  # fmt: skip
    args = p.parse_args(argv)
    if args.steps is not None and args.steps < 3:
        p.error("--steps must be >= 3")
    return args


def _parse_pose(text: str) -> list[float]:
    try:
        x, y, deg = (float(v) for v in text.split(","))
    except ValueError as e:
        raise UsageError(f"--sim-start must be 'x,y,deg', got {text!r}") from e
    return [x, y, math.radians(deg)]


def check_args(a: argparse.Namespace) -> None:
    """Refuse combinations that make no sense, with the reason (exit status 2)."""
    replay = a.camera.startswith("replay:")
    if a.camera not in ("oakd", "sim") and not replay:
        raise UsageError(f"--camera must be oakd, sim or replay:PATH, got {a.camera!r}")
    if replay and not a.camera[len("replay:") :]:
        raise UsageError("--camera replay:PATH needs a recording folder")
    if a.camera == "sim" and a.robot != "sim":
        raise UsageError("--camera sim renders the twin: it needs --robot sim")
    if a.camera == "oakd" and a.robot == "sim":
        raise UsageError("--robot sim drives the twin, which no OAK-D sees; use --camera sim")
    if a.mode.startswith("record") and replay:
        raise UsageError(f"{a.mode} needs a live camera, not a replay")
    if a.mode == "servo":
        if replay:
            raise UsageError("servo needs a live camera: a replay does not respond to commands")
        if a.ident is None or a.goal is None:
            raise UsageError("servo needs --ident PATH and --goal VALUE")
        if not a.ident.is_file():
            raise UsageError(f"--ident {a.ident}: no such file")
    if a.mode == "identify" and not replay and a.kind is None:
        raise UsageError("identify live needs --kind translation|rotation (or --camera replay:)")
    if a.fps is not None and not a.fps > 0:
        raise UsageError(f"--fps must be positive, got {a.fps}")
    if a.fps is not None and not math.isfinite(a.fps):
        raise UsageError(f"--fps must be finite, got {a.fps}")
    for flag in ("speed", "turns", "max_linear", "max_angular", "max_duration"):
        v = getattr(a, flag)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UsageError(f"--{flag.replace('_', '-')} must be positive and finite, got {v}")
    if a.goal is not None and not math.isfinite(a.goal):
        raise UsageError(f"--goal must be finite, got {a.goal}")
    if a.max_steps < 1:
        raise UsageError(f"--max-steps must be >= 1, got {a.max_steps}")
    for name in ("limits", "oakd", "rvr", "sim"):  # every hardware file, before any device
        _conf(name)
    safety_caps(a)
    if a.mode == "servo" or a.config is not None or a.set:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # said again when the servo starts
            servo_config(a)  # settings refused by name before any device opens
    if a.sim_start is not None:
        _parse_pose(a.sim_start)


def run_folder(a: argparse.Namespace) -> Path:
    name = a.name or f"{a.mode}-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    path = a.out / name
    n = 1
    while path.exists():
        path = a.out / f"{name}-{n}"
        n += 1
    path.mkdir(parents=True)
    return path


# ---- devices -------------------------------------------------------------------------------


class Devices:
    """Opens the camera and robot the arguments name; closes both (robot stopped first)."""

    def __init__(self, a: argparse.Namespace) -> None:
        self.a = a
        self.twin = None
        self.camera = None
        self.robot = None
        self.dt = 0.1
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> Devices:
        a = self.a
        try:
            if a.robot == "sim" or a.camera == "sim":
                self._open_twin()
            if a.camera == "oakd":
                from kpservo.hardware.oakd import OakDCamera

                c = _conf("oakd")
                fps = a.fps if a.fps is not None else c["fps"]
                self.camera = self._stack.enter_context(
                    OakDCamera(
                        int(c["width"]),
                        int(c["height"]),
                        fps,
                        preset=c["preset"],
                        timeout_s=float(c["timeout_s"]),
                        ir_projector=float(c["ir_projector"]),
                    )  # fmt: skip
                )
                self.dt = 1.0 / fps
            elif a.camera.startswith("replay:"):
                from kpservo.hardware.replay import ReplaySource

                self.camera = ReplaySource(a.camera[len("replay:") :])
                self.dt = float(self.camera.manifest.get("meta", {}).get("dt_s", 0.1))
            drives = not (a.mode == "identify" and a.camera.startswith("replay:"))
            if a.robot == "rvr" and drives:  # opened last: never woken when the camera fails
                from kpservo.hardware.rvr import RVRDriver

                c = _conf("rvr")
                self.robot = RVRDriver(
                    a.port or c["port"], baud=int(c["baud"]),
                    max_linear_m_s=float(c["max_linear_m_s"]),
                    max_angular_rad_s=float(c["max_angular_rad_s"]),
                    watchdog_timeout_s=float(c["watchdog_timeout_s"]),
                    response_timeout_s=float(c["response_timeout_s"]),
                    wake_settle_s=float(c["wake_settle_s"]), drive_mode=c["drive_mode"],
                )  # fmt: skip
                self._stack.enter_context(self.robot)
        except BaseException:
            self._stack.close()
            raise
        return self

    def _open_twin(self) -> None:
        import dataclasses

        from kpservo.sim.rvr import RVRTwin, RVRTwinConfig

        a = self.a
        c = _conf("sim")
        kw = {k: c[k] for k in ("seed", "width", "height", "velocity_noise_rel",
                                "track_asymmetry", "slip")}  # fmt: skip
        if a.sim_size:
            try:
                kw["width"], kw["height"] = (int(v) for v in a.sim_size.lower().split("x"))
            except ValueError as e:
                raise UsageError(f"--sim-size must be 'WxH', got {a.sim_size!r}") from e
        if a.seed is not None:
            kw["seed"] = a.seed
        fps = a.fps or 10.0
        cfg = dataclasses.replace(RVRTwinConfig(), dt_s=1.0 / fps, **kw)
        self.twin = self._stack.enter_context(RVRTwin(cfg))
        self.workspace_margin_px = float(c.get("workspace_margin_px", 4))
        if a.camera == "sim":
            self.camera = self.twin
        if a.robot == "sim":
            self.robot = self.twin
        self.dt = cfg.dt_s

    def workspace(self):
        """() -> reason string when the twin's robot has left the camera view, else None."""
        if self.twin is None:
            return None
        twin = self.twin

        def check():
            if not twin.in_view(self.workspace_margin_px):
                x, y, th = twin.pose_2d
                return f"the robot left the camera view at x={x:.3f} m, y={y:.3f} m"
            return None

        return check

    def __exit__(self, *exc) -> None:
        self._stack.close()


def safe_actuator(a, dev: Devices, estop):
    from kpservo.hardware.safety import SafeActuator

    twin = dev.twin
    return SafeActuator(
        dev.robot,
        **safety_caps(a),
        workspace=dev.workspace(),
        estop=estop,
        # The twin's clock is simulated: limit simulated time, not wall time.
        clock=(lambda: twin.time) if twin is not None and dev.robot is twin else None,
    )


@contextlib.contextmanager
def estop_listener(a, estop):
    """Read stdin for the e-stop key (cbreak mode on a terminal, restored on exit)."""
    if a.no_estop_key or sys.stdin is None or sys.stdin.closed:
        yield
        return
    restore = None
    if sys.stdin.isatty():
        import termios
        import tty

        fd = sys.stdin.fileno()
        old = termios.tcgetattr(fd)
        tty.setcbreak(fd)

        def restore():
            termios.tcsetattr(fd, termios.TCSADRAIN, old)

        print("e-stop: press 'q' or space", file=sys.stderr)
    estop.listen(sys.stdin)
    try:
        yield
    finally:
        if restore is not None:
            restore()


# ---- modes ---------------------------------------------------------------------------------


def _sim_pose(dev: Devices, a) -> list[float] | None:
    if dev.twin is None:
        return None
    return [float(v) for v in dev.twin.pose_2d]


def _start_twin(dev: Devices, a, default: list[float]) -> None:
    if dev.twin is not None:
        import numpy as np

        pose = _parse_pose(a.sim_start) if a.sim_start else default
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


def frame_clock(dev: Devices):
    """ "Now" on the camera's clock, for the servo loop's frame-age check: the twin's simulated
    time, or the host's monotonic clock for the OAK-D (DepthAI's ``getTimestamp`` is
    host-synchronised ``steady_clock``, which is ``time.monotonic`` here)."""
    if dev.twin is not None and dev.camera is dev.twin:
        twin = dev.twin
        return lambda: twin.time
    if dev.a.camera == "oakd":
        import time

        return time.monotonic
    return None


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
        "controller": {k: getattr(cfg, k) for k in _plain_fields(type(cfg))},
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


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    try:
        check_args(a)
    except UsageError as e:
        print(f"rvr_run: error: {e}", file=sys.stderr)
        return EXIT_USAGE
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


if __name__ == "__main__":
    sys.exit(main())
