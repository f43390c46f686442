"""OAK-D source: clear errors without depthai or a device; frame conversion against a fake
DepthAI; and, where the real depthai is installed, that every v3 name we use exists."""

from __future__ import annotations

import datetime
import sys
import types

import numpy as np
import pytest

from kpservo.hardware import oakd
from kpservo.hardware.oakd import OakDCamera, OakDError
from kpservo.pipeline.protocols import RGBDSource
from kpservo.rgbd import SourceTimeout


def test_missing_depthai_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "depthai", None)  # import depthai -> ImportError
    with pytest.raises(OakDError, match=r"depthai is not installed.*kpservo\[hardware\]"):
        OakDCamera()


def test_depthai_v2_is_refused(monkeypatch):
    monkeypatch.setitem(sys.modules, "depthai", types.SimpleNamespace(__version__="2.28.0"))
    with pytest.raises(OakDError, match="v3"):
        OakDCamera()


# -- a fake DepthAI v3 with just the surface the driver touches ------------------------------


class _Node:
    def __init__(self, log, kind):
        self.log, self.kind = log, kind
        self.inputs = _Inputs()
        self.depth = self.out = _Output(log, f"{kind}.out")

    def build(self, *args, **kwargs):
        self.log.append((self.kind, "build", args, kwargs))
        return self

    def requestOutput(self, size, **kw):
        self.log.append((self.kind, "requestOutput", size, kw))
        return _Output(self.log, f"{self.kind}.{size}")

    def __getattr__(self, name):  # setDepthAlign, setOutputSize, setSyncThreshold, ...
        def setter(*args):
            self.log.append((self.kind, name, args))

        return setter


class _Output:
    def __init__(self, log, name):
        self.log, self.name = log, name
        self.queue = None

    def link(self, inp):
        self.log.append(("link", self.name, inp))

    def createOutputQueue(self, maxSize, blocking):
        self.queue = _Queue()
        return self.queue


class _Inputs(dict):
    def __getitem__(self, k):
        return f"input:{k}"


class _Img:
    def __init__(self, arr, t):
        self.arr, self.t = arr, t

    def getCvFrame(self):
        return self.arr

    def getFrame(self):
        return self.arr

    def getTimestamp(self):
        return datetime.timedelta(seconds=self.t)


class _Queue:
    def __init__(self):
        self.items = []

    def get(self, timeout):
        assert isinstance(timeout, datetime.timedelta)
        return self.items.pop(0) if self.items else None


def fake_depthai(
    devices=1,
    K=((400.0, 0, 320.0), (0, 401.0, 199.0), (0, 0, 1)),
    lens=("Perspective", (0.0,) * 14),
):
    log = []
    state = {}

    class Pipeline:
        def __init__(self, device):
            state["pipeline"] = self
            self.running = False

        def create(self, cls):
            node = _Node(log, cls)
            if cls == "Sync":
                state["sync"] = node
            return node

        def start(self):
            self.running = True

        def isRunning(self):
            return self.running

        def stop(self):
            self.running = False
            log.append(("pipeline", "stop"))

    class Calib:
        def getCameraIntrinsics(self, socket, w, h):
            log.append(("calib", socket, w, h))
            return [list(r) for r in K]

        def getDistortionModel(self, socket):
            log.append(("lens model", socket))
            return lens[0]

        def getDistortionCoefficients(self, socket):
            log.append(("lens coeffs", socket))
            return list(lens[1])

    class Device:
        @staticmethod
        def getAllAvailableDevices():
            return ["dev"] * devices

        def readCalibration(self):
            return Calib()

        def setIrLaserDotProjectorIntensity(self, x):
            log.append(("ir", x))

        def close(self):
            log.append(("device", "close"))

    ns = types.SimpleNamespace(
        __version__="3.12.0",
        Pipeline=Pipeline,
        Device=Device,
        DeviceInfo=lambda x: x,
        CameraBoardSocket=types.SimpleNamespace(CAM_A="A", CAM_B="B", CAM_C="C"),
        CameraModel=types.SimpleNamespace(
            Perspective="Perspective", Fisheye="Fisheye", Equirectangular="Equirectangular"
        ),
        ImgFrame=types.SimpleNamespace(Type=types.SimpleNamespace(BGR888i="BGR888i")),
        node=types.SimpleNamespace(
            Camera="Camera",
            Sync="Sync",
            StereoDepth=types.SimpleNamespace(
                PresetMode=types.SimpleNamespace(DEFAULT="default", ROBOTICS="robotics")
            ),
        ),
    )
    return ns, log, state


@pytest.fixture
def fake(monkeypatch):
    dai, log, state = fake_depthai()
    monkeypatch.setitem(sys.modules, "depthai", dai)
    return dai, log, state


def test_no_device_is_a_clear_error(monkeypatch):
    dai, _, _ = fake_depthai(devices=0)
    monkeypatch.setitem(sys.modules, "depthai", dai)
    with pytest.raises(OakDError, match="no OAK-D device found"):
        OakDCamera()


def test_capture_converts_frames(fake):
    dai, log, state = fake
    cam = OakDCamera(640, 400, fps=10.0, ir_projector=0.5)
    assert isinstance(cam, RGBDSource)
    k = cam.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (400.0, 401.0, 320.0, 199.0, 640, 400)
    assert ("calib", "A", 640, 400) in log
    # Depth aligned to the colour camera at the colour size; threshold = half a period.
    kinds = [e for e in log if e[0] is dai.node.StereoDepth]
    assert (dai.node.StereoDepth, "setDepthAlign", ("A",)) in kinds
    assert (dai.node.StereoDepth, "setOutputSize", (640, 400)) in kinds
    sync_calls = [e for e in log if e[0] == "Sync" and e[1] == "setSyncThreshold"]
    assert sync_calls[0][2][0] == datetime.timedelta(seconds=0.05)
    assert ("ir", 0.5) in log

    bgr = np.zeros((400, 640, 3), np.uint8)
    bgr[..., 0] = 200  # blue in BGR
    depth_mm = np.full((400, 640), 1234, np.uint16)
    depth_mm[0, 0] = 0
    state["sync"].out.queue.items.append({"rgb": _Img(bgr, 12.5), "depth": _Img(depth_mm, 12.5)})
    f = cam.capture()
    assert f.rgb[0, 0].tolist() == [0, 0, 200], "BGR -> RGB"
    assert f.depth.dtype == np.float32 and f.depth[1, 1] == pytest.approx(1.234)
    assert f.depth[0, 0] == 0.0
    assert f.timestamp == 12.5 and f.index == 0
    with pytest.raises(OakDError, match="no frame from the OAK-D within") as info:
        cam.capture()
    assert isinstance(info.value, SourceTimeout)  # transient: the servo loops hold and retry
    cam.close()
    assert ("pipeline", "stop") in log and ("device", "close") in log
    with pytest.raises(OakDError, match="closed"):
        cam.capture()


def test_no_lens_in_the_calibration_is_the_pinhole(fake):
    cam = OakDCamera(640, 400)
    assert cam.intrinsics.is_pinhole
    assert ("lens model", "A") in fake[1] and ("lens coeffs", "A") in fake[1]
    cam.close()


def test_colour_lens_comes_from_the_device_calibration(monkeypatch, caplog):
    # A Perspective calibration gives 14 OpenCV-order values; the first 8 are the rational
    # Brown-Conrady model, the thin-prism/tilt tail is ignored with a warning.
    coeffs = (-0.1, 0.02, 0.001, -0.002, 0.003, 0.01, -0.02, 0.004) + (0.0, 0.0, 1e-4) + (0,) * 3
    dai, log, _ = fake_depthai(lens=("Perspective", coeffs))
    monkeypatch.setitem(sys.modules, "depthai", dai)
    with caplog.at_level("WARNING", logger="kpservo.hardware.oakd"):
        cam = OakDCamera(640, 400)
    d = cam.intrinsics.distortion
    assert d.model == "brown_conrady" and d.coeffs == coeffs[:8]
    assert "not modelled" in caplog.text
    cam.close()

    dai, _, _ = fake_depthai(lens=("Fisheye", (0.1, -0.02, 0.003, -0.0004) + (0.0,) * 10))
    monkeypatch.setitem(sys.modules, "depthai", dai)
    cam = OakDCamera(640, 400)
    assert cam.intrinsics.distortion.model == "fisheye"
    assert cam.intrinsics.distortion.coeffs == (0.1, -0.02, 0.003, -0.0004)
    cam.close()


def test_unmodelled_lens_is_refused(monkeypatch):
    dai, log, _ = fake_depthai(lens=("Equirectangular", (0.0,) * 14))
    monkeypatch.setitem(sys.modules, "depthai", dai)
    with pytest.raises(OakDError, match="lens model Equirectangular"):
        OakDCamera(640, 400)
    assert ("device", "close") in log


def test_wrong_frame_size_is_reported(fake):
    dai, log, state = fake
    cam = OakDCamera(640, 400)
    state["sync"].out.queue.items.append(
        {
            "rgb": _Img(np.zeros((480, 640, 3), np.uint8), 0.0),
            "depth": _Img(np.zeros((400, 640), np.uint16), 0.0),
        }
    )
    with pytest.raises(OakDError, match="unexpected frame sizes"):
        cam.capture()
    cam.close()


def test_unknown_preset(fake):
    with pytest.raises(OakDError, match="unknown StereoDepth preset"):
        OakDCamera(preset="NOPE")


def test_real_depthai_has_the_v3_names():
    dai = pytest.importorskip("depthai")
    assert str(dai.__version__).startswith("3.")
    for obj, names in [
        (dai.Pipeline, ["create", "start", "stop", "isRunning"]),
        (dai.node.Camera, ["build", "requestOutput"]),
        (
            dai.node.StereoDepth,
            [
                "build",
                "setDepthAlign",
                "setOutputSize",
                "setLeftRightCheck",
                "setSubpixel",
                "depth",
            ],
        ),
        (dai.node.Sync, ["setSyncThreshold", "inputs", "out"]),
        (dai.Node.Output, ["link", "createOutputQueue"]),
        (dai.MessageQueue, ["get"]),
        (
            dai.Device,
            [
                "getAllAvailableDevices",
                "readCalibration",
                "close",
                "setIrLaserDotProjectorIntensity",
            ],
        ),
        (
            dai.CalibrationHandler,
            ["getCameraIntrinsics", "getDistortionModel", "getDistortionCoefficients"],
        ),
        (dai.ImgFrame, ["getCvFrame", "getFrame", "getTimestamp"]),
    ]:
        missing = [n for n in names if not hasattr(obj, n)]
        assert not missing, f"{obj.__name__} lacks {missing}"
    for name in ("CAM_A", "CAM_B", "CAM_C"):
        assert hasattr(dai.CameraBoardSocket, name)
    for name in ("Perspective", "Fisheye"):
        assert hasattr(dai.CameraModel, name)
    assert hasattr(dai.ImgFrame.Type, "BGR888i")
    assert hasattr(dai.node.StereoDepth.PresetMode, "DEFAULT")
    assert oakd._import_depthai() is dai
