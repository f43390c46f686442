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
import sys
from pathlib import Path

from kpservo.pipeline.rvr.run import EXIT_USAGE, MODES, UsageError, check_args, run_mode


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


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    try:
        check_args(a)
    except UsageError as e:
        print(f"rvr_run: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    return run_mode(a)


if __name__ == "__main__":
    sys.exit(main())
