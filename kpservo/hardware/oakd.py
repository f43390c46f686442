"""Luxonis OAK-D (Pro) through DepthAI v3: colour + stereo depth aligned to colour.

The pipeline (DepthAI v3 API, docs.luxonis.com/software-v3): a ``Camera`` node on CAM_A gives
the colour stream (``requestOutput((W, H), BGR888i, fps)``; the 4:3 sensor is centre-cropped to
16:10 by the default resize mode); two ``Camera`` nodes on CAM_B/CAM_C feed ``StereoDepth``,
whose depth is aligned to CAM_A (``setDepthAlign``) and scaled to W×H (``setOutputSize``);
a ``Sync`` node pairs colour and depth by timestamp so every capture is one instant. Depth
arrives as uint16 millimetres and is returned as float32 metres (0 = no reading).

Intrinsics: from the device's factory calibration for CAM_A at W×H
(``CalibrationHandler.getCameraIntrinsics(CAM_A, W, H, keepAspectRatio=True)``, which models
the same centre crop), and its lens: ``getDistortionModel(CAM_A)`` (``CameraModel.Perspective``
→ Brown–Conrady, ``CameraModel.Fisheye`` → fisheye; any other model is refused) and
``getDistortionCoefficients(CAM_A)`` (14 values in OpenCV's order; the first 8, or 4 for the
fisheye, are kept: the thin-prism and tilt terms are not modelled and a warning says when they
are not 0). The coefficients act on normalised coordinates, so the crop and the scaling to W×H
leave them as they are. The colour stream is not undistorted on the device (v3 undistorts an
output only when asked, ``enableUndistortion``): keypoints are raw pixels, and the pipeline
undistorts them (``kpservo.lens``). Assumed, not checked here without a device: the depth that
``setDepthAlign(CAM_A)`` produces lies on that raw colour grid.

Timestamps: ``ImgFrame.getTimestamp()`` (device time synchronised to the host's steady
clock), in seconds.

``depthai`` is the optional ``hardware`` extra; without it, or without a device, opening raises
:class:`OakDError` with what to do.
"""

from __future__ import annotations

import datetime
import importlib
import logging
import math
from typing import Any

import numpy as np

from kpservo.lens import Distortion
from kpservo.rgbd import Intrinsics, RGBDFrame, SourceTimeout, mm_to_depth

log = logging.getLogger(__name__)


class OakDError(RuntimeError):
    """The OAK-D could not be used (depthai missing, no device, pipeline failure)."""


class OakDTimeout(OakDError, SourceTimeout):
    """No synchronised frame within ``timeout_s``: transient; the servo loops hold the robot
    and try again (``SourceTimeout``) rather than ending the run."""


def _import_depthai() -> Any:
    try:
        dai = importlib.import_module("depthai")
    except ImportError as e:
        raise OakDError(
            "depthai is not installed; the OAK-D needs the hardware extras: "
            "pip install 'kpservo[hardware]' (depthai==3.12.0)"
        ) from e
    version = getattr(dai, "__version__", "0")
    if not str(version).startswith("3."):
        raise OakDError(f"kpservo needs the DepthAI v3 API, found depthai {version}")
    return dai


def colour_distortion(dai: Any, calib: Any) -> Distortion:
    """The colour camera's (CAM_A) lens from a DepthAI ``CalibrationHandler``."""
    socket = dai.CameraBoardSocket.CAM_A
    model = calib.getDistortionModel(socket)
    coeffs = [float(c) for c in calib.getDistortionCoefficients(socket)]
    if model == dai.CameraModel.Perspective:
        kept, name = 8, "brown_conrady"
    elif model == dai.CameraModel.Fisheye:
        kept, name = 4, "fisheye"
    else:
        raise OakDError(
            f"the colour camera's calibration uses the lens model {model}, which kpservo does "
            "not model (only Perspective and Fisheye)"
        )
    if len(coeffs) < kept:
        raise OakDError(
            f"the colour camera's calibration has {len(coeffs)} distortion coefficients, "
            f"the {model} model needs {kept}"
        )
    if any(coeffs[kept:]):
        log.warning(
            "OAK-D colour lens: coefficients beyond the first %d (%s) are not modelled and "
            "are ignored",
            kept,
            coeffs[kept:],
        )
    try:
        return Distortion(name, tuple(coeffs[:kept]))
    except ValueError as e:
        raise OakDError(f"the colour camera's distortion coefficients are unusable: {e}") from e


class OakDCamera:
    """The OAK-D as an :class:`~kpservo.pipeline.protocols.RGBDSource`.

    Args:
        width, height: colour and depth size, pixels (640×400 by default, as in the paper).
        fps: frame rate of all three cameras.
        device_id: a device id or name to open (None: the first one found).
        preset: StereoDepth preset name (``"DEFAULT"``, ``"ROBOTICS"``, ``"HIGH_DETAIL"``...).
        timeout_s: ``capture()`` raises when no synchronised pair arrives in this time.
        ir_projector: dot-projector intensity in [0, 1] (OAK-D Pro only; 0 = off).
    """

    def __init__(
        self,
        width: int = 640,
        height: int = 400,
        fps: float = 10.0,
        *,
        device_id: str | None = None,
        preset: str = "DEFAULT",
        timeout_s: float = 2.0,
        ir_projector: float = 0.0,
    ) -> None:
        if width <= 0 or height <= 0 or not 0 < fps < math.inf:
            raise ValueError(
                f"need positive width, height and finite fps, got {width}x{height}@{fps}"
            )
        if not 0 < timeout_s < math.inf:
            raise ValueError(f"timeout_s must be positive and finite, got {timeout_s}")
        if not 0.0 <= ir_projector <= 1.0:
            raise ValueError(f"ir_projector must lie in [0, 1], got {ir_projector}")
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.timeout_s = float(timeout_s)
        dai = self._dai = _import_depthai()
        self._device = self._open_device(device_id)
        self._pipeline = None
        self._index = 0
        try:
            self._pipeline, self._queue = self._build(preset)
            calib = self._device.readCalibration()
            K = np.asarray(
                calib.getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, self.width, self.height),
                dtype=np.float64,
            )
            lens = colour_distortion(dai, calib)
            self._intrinsics = Intrinsics.from_K(K, self.width, self.height, lens)
            if ir_projector > 0:
                self._device.setIrLaserDotProjectorIntensity(float(ir_projector))
            self._pipeline.start()
        except OakDError:
            self.close()
            raise
        except Exception as e:  # noqa: BLE001 - DepthAI raises plain RuntimeErrors
            self.close()
            raise OakDError(f"could not start the OAK-D pipeline: {e}") from e

    def _open_device(self, device_id: str | None) -> Any:
        dai = self._dai
        try:
            if device_id is not None:
                return dai.Device(dai.DeviceInfo(device_id))
            if not dai.Device.getAllAvailableDevices():
                raise OakDError(
                    "no OAK-D device found: check the USB-C cable (USB 3 port, enough power) "
                    "and the udev rules (docs.luxonis.com: 'Linux udev rules')"
                )
            return dai.Device()
        except OakDError:
            raise
        except Exception as e:  # noqa: BLE001
            which = f"OAK-D {device_id!r}" if device_id else "the OAK-D"
            raise OakDError(f"could not open {which}: {e}") from e

    def _build(self, preset: str) -> tuple[Any, Any]:
        dai = self._dai
        size = (self.width, self.height)
        try:
            preset_mode = getattr(dai.node.StereoDepth.PresetMode, preset)
        except AttributeError as e:
            raise OakDError(f"unknown StereoDepth preset {preset!r}") from e
        p = dai.Pipeline(self._device)
        rgb_cam = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
        left = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
        right = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
        # The stereo pair runs at its native 640x400; depth is re-sampled to the colour view.
        stereo = p.create(dai.node.StereoDepth).build(
            left.requestOutput((640, 400), fps=self.fps),
            right.requestOutput((640, 400), fps=self.fps),
            presetMode=preset_mode,
        )
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
        stereo.setOutputSize(self.width, self.height)
        stereo.setLeftRightCheck(True)  # drops occluded, inconsistent disparities
        stereo.setSubpixel(True)  # finer depth steps at 1 m and beyond
        rgb = rgb_cam.requestOutput(size, type=dai.ImgFrame.Type.BGR888i, fps=self.fps)
        sync = p.create(dai.node.Sync)
        sync.setSyncThreshold(datetime.timedelta(seconds=0.5 / self.fps))
        rgb.link(sync.inputs["rgb"])
        stereo.depth.link(sync.inputs["depth"])
        # Newest pair only: a slow consumer gets the latest instant, not a backlog.
        queue = sync.out.createOutputQueue(maxSize=1, blocking=False)
        return p, queue

    # -- RGBDSource -----------------------------------------------------------------------
    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def capture(self) -> RGBDFrame:
        """The newest synchronised colour + depth pair (blocks up to ``timeout_s``)."""
        if self._pipeline is None:
            raise OakDError("the OAK-D is closed")
        if not self._pipeline.isRunning():
            raise OakDError("the OAK-D pipeline stopped (device unplugged or crashed?)")
        group = self._queue.get(datetime.timedelta(seconds=self.timeout_s))  # None on timeout
        if group is None:
            raise OakDTimeout(f"no frame from the OAK-D within {self.timeout_s:.1f} s")
        rgb_msg, depth_msg = group["rgb"], group["depth"]
        bgr = np.asarray(rgb_msg.getCvFrame())
        depth_mm = np.asarray(depth_msg.getFrame())
        h, w = self.height, self.width
        if bgr.shape != (h, w, 3) or depth_mm.shape != (h, w):
            raise OakDError(
                f"unexpected frame sizes from the OAK-D: colour {bgr.shape}, depth "
                f"{depth_mm.shape}, expected ({h}, {w}, 3) and ({h}, {w})"
            )
        depth = mm_to_depth(depth_mm)  # 0 stays 0 = no reading
        frame = RGBDFrame(
            np.ascontiguousarray(bgr[..., ::-1]),
            depth,
            self._intrinsics,
            rgb_msg.getTimestamp().total_seconds(),
            self._index,
        )
        self._index += 1
        return frame

    def close(self) -> None:
        p, self._pipeline = self._pipeline, None
        if p is not None:
            try:
                p.stop()
            except Exception as e:  # noqa: BLE001
                log.warning("stopping the OAK-D pipeline: %s", e)
        dev, self._device = getattr(self, "_device", None), None
        if dev is not None:
            try:
                dev.close()
            except Exception as e:  # noqa: BLE001
                log.warning("closing the OAK-D: %s", e)

    def __enter__(self) -> OakDCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
