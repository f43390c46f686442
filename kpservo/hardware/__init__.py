"""The thin real-time path: OAK-D camera, Sphero RVR+ driver, run recording and replay.

Device libraries (``depthai``, ``sphero_sdk``) are imported only when a device is opened, so
this package imports without the ``hardware`` extras. ``rvr_emulator`` is a fake RVR on a
pseudo-terminal for tests.
"""

from kpservo.hardware.oakd import OakDCamera, OakDError
from kpservo.hardware.recording import Recorder, RecordingActuator, RecordingSource
from kpservo.hardware.replay import EndOfRecording, RecordingError, ReplaySource
from kpservo.hardware.rvr import RVRDriver, RVRError

__all__ = [
    "EndOfRecording",
    "OakDCamera",
    "OakDError",
    "RVRDriver",
    "RVRError",
    "Recorder",
    "RecordingActuator",
    "RecordingError",
    "RecordingSource",
    "ReplaySource",
]
