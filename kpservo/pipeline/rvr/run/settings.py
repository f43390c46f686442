"""The run script's settings: its exit codes, the conf/hardware files, the controller and
estimator settings (``--config``, ``--set``), the safety caps and the start-up checks.

Everything here reads the command line's ``argparse.Namespace`` (``scripts/rvr_run.py``) and the
YAML files; nothing opens a device, so a bad argument or setting is refused (``UsageError``,
exit status 2) before any camera, robot or renderer starts.
"""

from __future__ import annotations

import argparse
import math
import warnings
from pathlib import Path

# conf/hardware/ of the checkout this package lies in (kpservo/pipeline/rvr/run/ -> the root)
HARDWARE_CONF_DIR = Path(__file__).resolve().parents[4] / "conf" / "hardware"

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_USAGE, EXIT_STOPPED, EXIT_DEVICE = 0, 1, 2, 3, 4
MODES = ("record-translation", "record-rotation", "identify", "servo")


class UsageError(ValueError):
    """A bad combination of arguments (exit status 2)."""


def _yaml_path(name: str) -> Path:
    return HARDWARE_CONF_DIR / f"{name}.yaml"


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


def hardware_conf(name: str) -> dict:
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


def plain_fields(cls) -> dict:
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


def read_settings(a: argparse.Namespace) -> dict[str, dict]:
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
        known = plain_fields(classes[name])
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

    st = read_settings(a)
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
    c = hardware_conf("limits")
    caps = {
        "max_linear_m_s": c["max_linear_m_s"] if a.max_linear is None else a.max_linear,
        "max_angular_rad_s": c["max_angular_rad_s"] if a.max_angular is None else a.max_angular,
        "max_duration_s": c["max_duration_s"] if a.max_duration is None else a.max_duration,
    }
    if a.robot == "rvr":
        robot = hardware_conf("rvr")
        for name in ("max_linear_m_s", "max_angular_rad_s"):
            if caps[name] > robot[name]:
                raise UsageError(
                    f"safety cap {name}={caps[name]} exceeds the robot's limit {robot[name]} "
                    "(conf/hardware/rvr.yaml)"
                )
    return caps


def parse_pose(text: str) -> list[float]:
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
        hardware_conf(name)
    safety_caps(a)
    if a.mode == "servo" or a.config is not None or a.set:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # said again when the servo starts
            servo_config(a)  # settings refused by name before any device opens
    if a.sim_start is not None:
        parse_pose(a.sim_start)
