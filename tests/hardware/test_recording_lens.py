"""Recordings keep the colour camera's lens: stored, replayed, and absent in old recordings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kpservo.hardware.recording import Recorder, with_crc
from kpservo.hardware.replay import RecordingError, ReplaySource
from kpservo.lens import Distortion
from kpservo.rgbd import Intrinsics, RGBDFrame

LENS = Distortion("brown_conrady", (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
INTR = Intrinsics(50.0, 52.0, 15.5, 11.5, 32, 24, LENS)


def _record(path, intr: Intrinsics, n: int = 2) -> None:
    rng = np.random.default_rng(0)
    with Recorder(path, intr) as rec:
        for i in range(n):
            rgb = rng.integers(0, 256, size=(24, 32, 3), dtype=np.uint8)
            depth = rng.uniform(0.3, 3.0, size=(24, 32)).astype(np.float32)
            rec.add_frame(RGBDFrame(rgb, depth, intr, timestamp=0.1 * i, index=i))


def _rewrite_intrinsics(path, edit) -> None:
    p = path / "intrinsics.json"
    d = json.loads(p.read_text())
    d.pop("crc32")
    edit(d)
    p.write_text(json.dumps(with_crc(d)))


@pytest.mark.parametrize(
    "lens",
    [LENS, Distortion("fisheye", (0.1, -0.02, 0.003, -0.0004)), Distortion()],
    ids=["brown_conrady", "fisheye", "none"],
)
def test_lens_round_trips(tmp_path, lens):
    intr = Intrinsics(50.0, 52.0, 15.5, 11.5, 32, 24, lens)
    _record(tmp_path / "run", intr)
    stored = json.loads((tmp_path / "run" / "intrinsics.json").read_text())
    assert stored["distortion_model"] == lens.model
    assert stored["distortion"] == list(lens.coeffs)
    src = ReplaySource(tmp_path / "run")
    assert src.intrinsics == intr
    assert src.capture().intrinsics.distortion == lens


def test_recording_without_the_lens_keys_replays_as_pinhole(tmp_path):
    _record(tmp_path / "run", INTR)
    _rewrite_intrinsics(
        tmp_path / "run", lambda d: [d.pop(k) for k in ("distortion_model", "distortion")]
    )
    src = ReplaySource(tmp_path / "run")
    assert src.intrinsics.is_pinhole
    assert src.intrinsics == INTR.pinhole()


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d.update(distortion=[0.1, 0.2, 0.3]), r"intrinsics\.json: bad distortion"),
        (lambda d: d.update(distortion="0.1 0.2"), r"intrinsics\.json: distortion is"),
        (lambda d: d.update(distortion_model="kannala"), r"intrinsics\.json: bad distortion"),
        (lambda d: d.update(cx=40.0), r"intrinsics\.json: principal point .* outside"),
        (lambda d: d.update(cy=-3.0), r"intrinsics\.json: principal point .* outside"),
    ],
    ids=["count", "type", "model", "cx", "cy"],
)
def test_bad_lens_or_principal_point_is_refused_by_name(tmp_path, edit, match):
    _record(tmp_path / "run", INTR)
    _rewrite_intrinsics(tmp_path / "run", edit)
    with pytest.raises(RecordingError, match=match):
        ReplaySource(tmp_path / "run")


def test_image_of_another_size_than_the_intrinsics_is_refused_by_name(tmp_path):
    _record(tmp_path / "run", INTR)
    _rewrite_intrinsics(tmp_path / "run", lambda d: d.update(width=30, cx=14.5))
    src = ReplaySource(tmp_path / "run")
    with pytest.raises(RecordingError, match=r"rgb/000000\.png.*intrinsics\.json says"):
        src.capture()
