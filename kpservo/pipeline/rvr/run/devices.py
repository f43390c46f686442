"""The run script's devices: the camera and robot its arguments name (OAK-D, RVR+, their MuJoCo
twin, a replay), the safety layer in front of the robot, the e-stop key and the frame clock.

Device modules are imported where a device is opened, so the start-up checks never load them.
"""

from __future__ import annotations

import argparse
import contextlib
import sys

from kpservo.pipeline.rvr.run.settings import UsageError, hardware_conf, safety_caps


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

                c = hardware_conf("oakd")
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

                c = hardware_conf("rvr")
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
        c = hardware_conf("sim")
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
