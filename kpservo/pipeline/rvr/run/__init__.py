"""The hardware run script's machinery (``scripts/rvr_run.py`` keeps only its command line).

One concern a module:

- ``settings``: exit codes, the conf/hardware/*.yaml files (known keys, types), the controller
  / estimator / tracking settings (``--config``, ``--set``), the safety caps, ``check_args``
  (every refusal before a device opens, ``UsageError``).
- ``devices``: ``Devices`` (camera and robot: OAK-D, RVR+, the twin, a replay), the
  ``SafeActuator`` in front of the robot, the e-stop key, the camera's clock.
- ``modes``: record-translation / record-rotation, identify, servo, and ``run_mode``, which
  runs one with its devices and writes ``result.json``.
"""

from kpservo.pipeline.rvr.run.devices import Devices, estop_listener, frame_clock, safe_actuator
from kpservo.pipeline.rvr.run.modes import (
    do_identify,
    do_record,
    do_servo,
    run_folder,
    run_mode,
)
from kpservo.pipeline.rvr.run.settings import (
    EXIT_DEVICE,
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    EXIT_STOPPED,
    EXIT_USAGE,
    HARDWARE_CONF_DIR,
    MODES,
    SCHEMAS,
    SETTINGS_SECTIONS,
    UsageError,
    check_args,
    hardware_conf,
    parse_pose,
    read_settings,
    safety_caps,
    servo_config,
)

__all__ = [
    "EXIT_DEVICE",
    "EXIT_NOT_CONVERGED",
    "EXIT_OK",
    "EXIT_STOPPED",
    "EXIT_USAGE",
    "HARDWARE_CONF_DIR",
    "MODES",
    "SCHEMAS",
    "SETTINGS_SECTIONS",
    "Devices",
    "UsageError",
    "check_args",
    "do_identify",
    "do_record",
    "do_servo",
    "estop_listener",
    "frame_clock",
    "hardware_conf",
    "parse_pose",
    "read_settings",
    "run_folder",
    "run_mode",
    "safe_actuator",
    "safety_caps",
    "servo_config",
]
