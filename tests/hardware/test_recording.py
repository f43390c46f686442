"""Recording and replay: round trip, crash safety under SIGKILL, refusal of damaged folders."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from kpservo.hardware.recording import (
    Recorder,
    RecordingActuator,
    RecordingSource,
    with_crc,
)
from kpservo.hardware.replay import EndOfRecording, RecordingError, ReplaySource
from kpservo.pipeline.protocols import RGBDSource
from kpservo.rgbd import Intrinsics, RGBDFrame, depth_to_mm, mm_to_depth

INTR = Intrinsics(50.0, 52.0, 15.5, 11.5, 32, 24)


def make_frame(i: int, rng: np.random.Generator, smooth: bool = False) -> RGBDFrame:
    if smooth:  # JPEG-friendly: gradients
        yy, xx = np.mgrid[0:24, 0:32]
        rgb = np.stack([xx * 8, yy * 10, (xx + yy + 10 * i) * 4], axis=-1) % 256
        rgb = rgb.astype(np.uint8)
    else:
        rgb = rng.integers(0, 256, size=(24, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 3.0, size=(24, 32)).astype(np.float32)
    depth[0, :4] = 0.0
    depth[1, :2] = np.nan
    return RGBDFrame(rgb, depth, INTR, timestamp=10.0 + 0.1 * i, index=100 + i)


def record(path, n, rgb_format="png", seed=0):
    rng = np.random.default_rng(seed)
    frames = [make_frame(i, rng, smooth=rgb_format == "jpg") for i in range(n)]
    with Recorder(path, INTR, rgb_format=rgb_format, meta={"robot": "test"}) as rec:
        for i, f in enumerate(frames):
            rec.add_frame(f)
            rec.add_command(np.array([0.1 * i, -0.2]), 0.1, timestamp=f.timestamp)
    return frames


def test_depth_codec():
    d = np.array([[0.0, np.nan, np.inf, -1.0], [0.0004, 0.0006, 1.2344, 70.0]], np.float32)
    mm = depth_to_mm(d)
    assert mm.dtype == np.uint16
    assert mm.tolist() == [[0, 0, 0, 0], [0, 1, 1234, 0]]
    assert mm_to_depth(mm)[1, 2] == pytest.approx(1.234, abs=1e-6)
    assert mm_to_depth(mm).dtype == np.float32


def test_round_trip_png(tmp_path):
    frames = record(tmp_path / "run", 5)
    src = ReplaySource(tmp_path / "run")
    assert isinstance(src, RGBDSource)
    assert src.complete and len(src) == 5 and src.intrinsics == INTR
    for f in frames:
        g = src.capture()
        np.testing.assert_array_equal(g.rgb, f.rgb)
        valid = np.isfinite(f.depth) & (f.depth > 0)
        np.testing.assert_array_equal(g.depth == 0, ~valid)
        assert np.max(np.abs(g.depth[valid] - f.depth[valid])) <= 0.0005 + 1e-6
        assert g.timestamp == f.timestamp
    with pytest.raises(EndOfRecording, match="end of recording after 5 frames"):
        src.capture()
    assert [c["u"] for c in src.commands][1] == [0.1, -0.2]
    assert src.manifest["meta"] == {"robot": "test"}


def test_jpeg_and_looping(tmp_path):
    frames = record(tmp_path / "run", 3, rgb_format="jpg")
    src = ReplaySource(tmp_path / "run", loop=True)
    got = [src.capture() for _ in range(7)]
    # JPEG is lossy but close on smooth images; depth stays lossless (PNG).
    assert np.mean(np.abs(got[0].rgb.astype(int) - frames[0].rgb)) < 8
    assert np.max(np.abs(got[0].depth - np.nan_to_num(frames[0].depth))) <= 0.0005 + 1e-6
    np.testing.assert_array_equal(got[3].rgb, got[0].rgb)
    ts = [g.timestamp for g in got]
    assert np.all(np.diff(ts) > 0) and ts[3] == pytest.approx(ts[0] + 0.3)
    assert [g.index for g in got] == list(range(7))


def test_recording_wrappers(tmp_path):
    class Src:
        intrinsics = INTR

        def __init__(self):
            self.rng = np.random.default_rng(1)
            self.i = 0
            self.closed = False

        def capture(self):
            self.i += 1
            return make_frame(self.i, self.rng)

        def close(self):
            self.closed = True

    class Act:
        num_inputs = 2

        def __init__(self):
            self.got = []

        def apply(self, u, dt):
            self.got.append(u)

        def stop(self):
            self.got.append("stop")

    rec = Recorder(tmp_path / "r", INTR)
    src, act = RecordingSource(Src(), rec), RecordingActuator(Act(), rec)
    f = src.capture()
    act.apply(np.array([0.1, 0.2]), 0.1)
    act.stop()
    src.close()
    assert src.source.closed and act.actuator.got[-1] == "stop"
    rep = ReplaySource(tmp_path / "r")
    np.testing.assert_array_equal(rep.capture().rgb, f.rgb)
    assert [c["kind"] for c in rep.commands] == ["apply", "stop"]
    assert rep.commands[0]["frame"] == 0


def test_refuses_non_empty_folder(tmp_path):
    (tmp_path / "x").write_text("hi")
    with pytest.raises(FileExistsError):
        Recorder(tmp_path, INTR)


def test_frame_with_other_intrinsics_is_refused(tmp_path):
    rng = np.random.default_rng(0)
    rec = Recorder(tmp_path / "r", Intrinsics(40.0, 40.0, 15.5, 11.5, 32, 24))
    with pytest.raises(ValueError, match="intrinsics"):
        rec.add_frame(make_frame(0, rng))


# -- damaged recordings -------------------------------------------------------------------


def test_missing_folder_and_manifest(tmp_path):
    with pytest.raises(RecordingError, match="no such directory"):
        ReplaySource(tmp_path / "nope")
    record(tmp_path / "run", 2)
    (tmp_path / "run" / "manifest.json").write_text("{not json")
    with pytest.raises(RecordingError, match=r"manifest\.json: not valid JSON"):
        ReplaySource(tmp_path / "run")


def test_missing_image_is_named(tmp_path):
    record(tmp_path / "run", 3)
    os.remove(tmp_path / "run" / "depth" / "000001.png")
    with pytest.raises(RecordingError, match=r"depth/000001\.png: missing"):
        ReplaySource(tmp_path / "run")


def test_corrupt_image_is_named(tmp_path):
    record(tmp_path / "run", 3)
    p = tmp_path / "run" / "rgb" / "000002.png"
    p.write_bytes(p.read_bytes()[:-20])  # truncated file
    with pytest.raises(RecordingError, match=r"rgb/000002\.png: corrupt"):
        ReplaySource(tmp_path / "run")
    # Without the CRC pass the decoder still refuses it, naming the file.
    src = ReplaySource(tmp_path / "run", verify=False)
    src.capture(), src.capture()
    with pytest.raises(RecordingError, match=r"rgb/000002\.png"):
        src.capture()


def test_truncated_complete_recording_is_refused(tmp_path):
    record(tmp_path / "run", 3)
    f = tmp_path / "run" / "frames.jsonl"
    data = f.read_bytes()
    f.write_bytes(data[: data.rindex(b"\n", 0, len(data) - 1) + 10])  # cut inside the last line
    with pytest.raises(RecordingError, match=r"frames\.jsonl: truncated"):
        ReplaySource(tmp_path / "run")
    f.write_bytes(data[: data.rindex(b"\n", 0, len(data) - 1) + 1])  # drop the last line whole
    with pytest.raises(RecordingError, match="2 frame lines, manifest counts 3"):
        ReplaySource(tmp_path / "run")


def test_garbled_middle_line_is_refused_even_for_killed_runs(tmp_path):
    record(tmp_path / "run", 3)
    m = json.loads((tmp_path / "run" / "manifest.json").read_text())
    m["complete"] = False
    (tmp_path / "run" / "manifest.json").write_text(json.dumps(with_crc(m)))
    f = tmp_path / "run" / "frames.jsonl"
    lines = f.read_text().splitlines(keepends=True)
    lines[1] = "{garbage\n"
    f.write_text("".join(lines))
    with pytest.raises(RecordingError, match=r"frames\.jsonl: line 2 is not valid JSON"):
        ReplaySource(tmp_path / "run")


# -- crash safety ---------------------------------------------------------------------------

CHILD = textwrap.dedent(
    """
    import sys, numpy as np
    from kpservo.hardware.recording import Recorder
    from kpservo.rgbd import Intrinsics, RGBDFrame
    intr = Intrinsics(300.0, 300.0, 159.5, 99.5, 320, 200)
    rng = np.random.default_rng(0)
    rec = Recorder(sys.argv[1], intr, background=sys.argv[2] == "1")
    i = 0
    while True:
        rgb = rng.integers(0, 256, size=(200, 320, 3), dtype=np.uint8)
        depth = rng.uniform(0.5, 2.0, size=(200, 320)).astype(np.float32)
        rec.add_frame(RGBDFrame(rgb, depth, intr, timestamp=0.1 * i, index=i))
        rec.add_command(np.array([0.1, 0.0]), 0.1)
        if i == 0:
            rec.flush()  # background mode acknowledges queued frames: make one durable first
        print(i, flush=True)
        i += 1
    """
)


@pytest.mark.parametrize("background", [False, True])
def test_sigkill_mid_run_leaves_readable_recording(tmp_path, background):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(run), str(int(background))],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        acked, deadline = -1, time.monotonic() + 60
        while acked < 5 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            acked = int(line)
        assert acked >= 5, "the child never recorded 6 frames"
        os.kill(proc.pid, signal.SIGKILL)  # mid-frame, most likely: it records flat out
    finally:
        proc.kill()
        proc.wait(10)
        proc.stdout.close()
    src = ReplaySource(run)
    assert not src.complete
    if not background:  # synchronous writes: every acknowledged frame is on disk
        assert len(src) >= acked + 1, "every acknowledged frame must be readable"
    for i in range(len(src)):
        f = src.capture()
        assert f.index == i and f.rgb.shape == (200, 320, 3)
        assert np.all((f.depth >= 0.5 - 1e-3) & (f.depth <= 2.0 + 1e-3))
    with pytest.raises(EndOfRecording):
        src.capture()


def test_partial_tail_of_killed_run_is_dropped(tmp_path):
    record(tmp_path / "run", 3)
    m = json.loads((tmp_path / "run" / "manifest.json").read_text())
    m.update(complete=False, num_frames=2)
    (tmp_path / "run" / "manifest.json").write_text(json.dumps(with_crc(m)))
    f = tmp_path / "run" / "frames.jsonl"
    data = f.read_bytes()
    f.write_bytes(data[:-15])  # the kill came while the third line was being appended
    src = ReplaySource(tmp_path / "run")
    assert len(src) == 2 and not src.complete


def test_version_1_recordings_still_replay_and_v2_needs_its_crcs(tmp_path):
    """Format 2 added a crc32 to every JSON document; a version-1 folder (none) still reads,
    a version-2 document without its crc32 is refused, naming the file."""
    record(tmp_path / "run", 2)
    run = tmp_path / "run"
    want = [f.rgb.copy() for f in ReplaySource(run)]
    m = json.loads((run / "manifest.json").read_text())
    assert m["version"] == 2 and "crc32" in m
    for name in ("frames.jsonl", "commands.jsonl"):
        recs = [json.loads(x) for x in (run / name).read_text().splitlines()]
        assert all("crc32" in r for r in recs)
        (run / name).write_text("".join(json.dumps({k: v for k, v in r.items() if k != "crc32"})
                                        + "\n" for r in recs))  # fmt: skip
    with pytest.raises(RecordingError, match=r"frames\.jsonl: line 1: no crc32 field"):
        ReplaySource(run)
    for name in ("manifest.json", "intrinsics.json"):
        d = json.loads((run / name).read_text())
        d.pop("crc32")
        if name == "manifest.json":
            d["version"] = 1
        (run / name).write_text(json.dumps(d))
    src = ReplaySource(run)
    assert src.version == 1 and len(src) == 2
    np.testing.assert_array_equal(src.capture().rgb, want[0])


def test_background_writer_error_surfaces(tmp_path, monkeypatch):
    import kpservo.hardware.recording as recording

    real = recording._encode
    calls = {"n": 0}

    def flaky(ext, img, params):
        calls["n"] += 1
        if calls["n"] == 5:  # third frame's rgb (two images per frame)
            raise OSError("disk full")
        return real(ext, img, params)

    monkeypatch.setattr(recording, "_encode", flaky)
    rng = np.random.default_rng(0)
    rec = Recorder(tmp_path / "r", INTR, background=True)
    for i in range(3):
        rec.add_frame(make_frame(i, rng))
    with pytest.raises(RuntimeError, match="writing frame 2 failed"):
        rec.flush()
    with pytest.raises(RuntimeError, match="holds frames 0..1"):
        rec.close()
    src = ReplaySource(tmp_path / "r")
    assert len(src) == 2 and "disk full" in src.manifest["meta"]["writer_error"]


def test_background_and_sync_write_the_same(tmp_path):
    rng = np.random.default_rng(5)
    frames = [make_frame(i, rng) for i in range(4)]
    for bg in (False, True):
        with Recorder(tmp_path / f"r{bg}", INTR, background=bg) as rec:
            for f in frames:
                rec.add_frame(f)
    a, b = ReplaySource(tmp_path / "rFalse"), ReplaySource(tmp_path / "rTrue")
    for _ in frames:
        fa, fb = a.capture(), b.capture()
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth, fb.depth)
