"""Crash-safe recording of a run into a folder, readable back by :class:`ReplaySource`.

Layout (format ``kpservo-recording``, version 2)::

    RUN/manifest.json     format, version, num_frames, complete, rgb_format, depth_scale_m, meta
    RUN/intrinsics.json   fx, fy, cx, cy, width, height of the colour camera; its lens as
                          distortion_model ("brown_conrady" / "fisheye") and distortion (the
                          OpenCV-order coefficients, [] = none; a file without the two keys,
                          from before they were written, replays as the pinhole)
    RUN/frames.jsonl      one line per frame: index, timestamp, rgb, depth (relative paths), crc32s
    RUN/commands.jsonl    one line per command: index, timestamp, u, dt, frame (last frame index)
    RUN/rgb/NNNNNN.png    (or .jpg) colour, RGB
    RUN/depth/NNNNNN.png  uint16 millimetres, 0 = no reading

Why it survives SIGKILL: each image is written to a temporary name, fsync'd and renamed into
place *before* its line is appended to ``frames.jsonl`` (flushed + fsync'd), so every complete
line names files that are whole; a kill can only leave an unreferenced image or a last line
without its newline, both of which the reader ignores. The manifest is rewritten atomically
(temporary file + ``os.replace``) after every frame and marked ``complete`` on close, so a
reader can tell a finished run from a killed one; the line files, not the manifest counter,
are the record of what landed.

Every JSON document (the manifest, the intrinsics, each line) carries ``crc32``: the CRC32 of
its other fields in canonical form (``canonical_json``), so that a changed digit inside a
number is caught, not read as a different value. Version 1 (no such field) still replays.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kpservo.rgbd import DEPTH_SCALE_M, Intrinsics, RGBDFrame, depth_to_mm

FORMAT = "kpservo-recording"
VERSION = 2
READABLE_VERSIONS = (1, 2)  # version 1: the same layout without the per-document crc32


def canonical_json(record: dict) -> bytes:
    """The bytes a document's ``crc32`` covers: every field but ``crc32``, keys sorted."""
    body = {k: v for k, v in record.items() if k != "crc32"}
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def with_crc(record: dict) -> dict:
    """``record`` plus its ``crc32`` (see ``canonical_json``)."""
    return {**record, "crc32": zlib.crc32(canonical_json(record))}


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _encode(ext: str, img: np.ndarray, params: list[int]) -> bytes:
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {img.shape} {img.dtype} image as {ext}")
    return buf.tobytes()


class Recorder:
    """Writes frames and commands of one run into ``path`` (created; must be new or empty).

    Args:
        path: the run folder.
        intrinsics: of the colour camera; every frame must match it.
        rgb_format: ``"png"`` (lossless, default) or ``"jpg"``.
        jpeg_quality: 0–100, for ``"jpg"``.
        meta: JSON-serialisable extras stored in the manifest (robot, mode, seed, ...).
        fsync: fsync every file (off only for throw-away recordings; crash safety needs it).
        background: encode and write frames on a writer thread, so ``add_frame`` returns at
            once (PNG encoding and three fsyncs of a 640×400 frame take tens of ms, most of a
            10 Hz control period). The writer keeps the same order of writes, so a kill still
            leaves every frame it finished; ``flush()`` waits for it.
        max_pending: frames the writer may lag behind; beyond that ``add_frame`` blocks
            (back-pressure: frames are never dropped).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        intrinsics: Intrinsics,
        *,
        rgb_format: str = "png",
        jpeg_quality: int = 95,
        meta: dict[str, Any] | None = None,
        fsync: bool = True,
        background: bool = True,
        max_pending: int = 30,
    ) -> None:
        if rgb_format not in ("png", "jpg"):
            raise ValueError(f"rgb_format must be 'png' or 'jpg', got {rgb_format!r}")
        self.path = Path(path)
        if self.path.exists() and any(self.path.iterdir()):
            raise FileExistsError(f"recording folder {self.path} exists and is not empty")
        (self.path / "rgb").mkdir(parents=True, exist_ok=True)
        (self.path / "depth").mkdir(exist_ok=True)
        self.intrinsics = intrinsics
        self.rgb_format = rgb_format
        self._rgb_params = (
            [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if rgb_format == "jpg" else []
        )
        self.meta = dict(meta or {})
        self._fsync = fsync
        self.num_frames = 0  # frames on disk
        self._submitted = 0  # frames handed to add_frame
        self.num_commands = 0
        self._closed = False
        self._manifest_lock = threading.Lock()
        intr = {k: getattr(intrinsics, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}
        intr["distortion_model"] = intrinsics.distortion.model
        intr["distortion"] = list(intrinsics.distortion.coeffs)
        _write_atomic(self.path / "intrinsics.json", json.dumps(with_crc(intr), indent=1).encode())
        self._frames = open(self.path / "frames.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._commands = open(self.path / "commands.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._created = time.time()
        self._write_manifest(complete=False)
        if fsync:
            _fsync_dir(self.path)
        self._writer_error: BaseException | None = None
        self._queue: queue.Queue | None = None
        if background:
            self._queue = queue.Queue(maxsize=max(1, int(max_pending)))
            self._writer = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
            self._writer.start()

    # -- writing --------------------------------------------------------------------------
    def add_frame(self, frame: RGBDFrame) -> int:
        """Store one frame; returns its index in the recording. Durable when it returns unless
        ``background`` (then after ``flush()``/``close()``)."""
        self._check_open()
        if frame.intrinsics != self.intrinsics:
            raise ValueError(
                f"frame intrinsics {frame.intrinsics} differ from the recording's {self.intrinsics}"
            )
        i = self._submitted
        self._submitted += 1
        if self._queue is None:
            self._write_frame(i, frame)
        else:  # copies: the source may reuse its buffers
            self._queue.put((i, frame.rgb.copy(), frame.depth.copy(), frame.timestamp, frame.index))
        return i

    def flush(self) -> None:
        """Wait until every frame handed to ``add_frame`` is on disk; re-raises a writer error."""
        if self._closed:
            return
        if self._queue is not None:
            self._queue.join()
        self._check_open()

    def _write_loop(self) -> None:
        assert self._queue is not None
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._writer_error is None:  # after a failure, drain so producers never block
                    i, rgb, depth, ts, idx = item
                    self._write_frame(i, RGBDFrame(rgb, depth, self.intrinsics, ts, idx))
            except BaseException as e:  # noqa: BLE001 - re-raised in the producer's thread
                self._writer_error = e
            finally:
                self._queue.task_done()

    def _write_frame(self, i: int, frame: RGBDFrame) -> None:
        rgb_rel = f"rgb/{i:06d}.{self.rgb_format}"
        depth_rel = f"depth/{i:06d}.png"
        rgb_bytes = _encode(f".{self.rgb_format}", frame.rgb[..., ::-1], self._rgb_params)
        depth_bytes = _encode(".png", depth_to_mm(frame.depth), [])
        self._put(self.path / rgb_rel, rgb_bytes)
        self._put(self.path / depth_rel, depth_bytes)
        line = {
            "index": i,
            "timestamp": float(frame.timestamp),
            "source_index": int(frame.index),
            "rgb": rgb_rel,
            "depth": depth_rel,
            "rgb_crc32": zlib.crc32(rgb_bytes),
            "depth_crc32": zlib.crc32(depth_bytes),
        }
        self._append(self._frames, line)
        self.num_frames = i + 1
        self._write_manifest(complete=False)

    def add_command(
        self, u: np.ndarray, dt: float, timestamp: float | None = None, kind: str = "apply"
    ) -> None:
        """Store one actuator command ``u`` (applied for ``dt`` s) at ``timestamp`` (monotonic).

        ``kind`` is ``"apply"`` or ``"stop"``.
        """
        self._check_open()
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        line = {
            "index": self.num_commands,
            "timestamp": time.monotonic() if timestamp is None else float(timestamp),
            "u": [float(x) for x in u],
            "dt": float(dt),
            "kind": kind,
            "frame": self._submitted - 1,
        }
        self._append(self._commands, line)
        self.num_commands += 1

    def close(self, **final_meta: Any) -> None:
        """Mark the recording complete (extra ``final_meta`` lands in the manifest's meta)."""
        if self._closed:
            return
        self._closed = True
        if self._queue is not None:
            self._queue.put(None)
            self._writer.join()
        self.meta.update(final_meta)
        if self._writer_error is not None:
            self.meta["writer_error"] = repr(self._writer_error)
        self._frames.close()
        self._commands.close()
        self._write_manifest(complete=True)
        if self._writer_error is not None:
            raise RuntimeError(
                f"recording {self.path}: writing frame {self.num_frames} failed; the recording "
                f"holds frames 0..{self.num_frames - 1}"
            ) from self._writer_error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(**({"ended_by": exc_type.__name__} if exc_type is not None else {}))

    @property
    def closed(self) -> bool:
        return self._closed

    # -- internals ------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"recording {self.path} is closed")
        if self._writer_error is not None:
            raise RuntimeError(
                f"recording {self.path}: writing frame {self.num_frames} failed"
            ) from self._writer_error

    def _put(self, path: Path, data: bytes) -> None:
        if self._fsync:
            _write_atomic(path, data)
        else:
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, path)

    def _append(self, f, record: dict) -> None:
        f.write(json.dumps(with_crc(record)) + "\n")
        f.flush()
        if self._fsync:
            os.fsync(f.fileno())

    def _write_manifest(self, complete: bool) -> None:
        with self._manifest_lock:
            self._write_manifest_locked(complete)

    def _write_manifest_locked(self, complete: bool) -> None:
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "created_unix": self._created,
            "complete": complete,
            "num_frames": self.num_frames,
            "num_commands": self.num_commands,
            "rgb_format": self.rgb_format,
            "depth_scale_m": DEPTH_SCALE_M,
            "meta": self.meta,
        }
        _write_atomic(
            self.path / "manifest.json", json.dumps(with_crc(manifest), indent=1).encode()
        )


class RecordingSource:
    """An RGBDSource that records every frame it passes on (``recorder`` closed with it)."""

    def __init__(self, source: Any, recorder: Recorder) -> None:
        self.source = source
        self.recorder = recorder

    @property
    def intrinsics(self) -> Intrinsics:
        return self.source.intrinsics

    def capture(self) -> RGBDFrame:
        frame = self.source.capture()
        self.recorder.add_frame(frame)
        return frame

    def close(self) -> None:
        try:
            self.recorder.close()
        finally:
            self.source.close()


class RecordingActuator:
    """An Actuator that records every command before passing it on."""

    def __init__(self, actuator: Any, recorder: Recorder) -> None:
        self.actuator = actuator
        self.recorder = recorder

    @property
    def num_inputs(self) -> int:
        return self.actuator.num_inputs

    def apply(self, u: np.ndarray, dt: float) -> None:
        self.recorder.add_command(u, dt)
        self.actuator.apply(u, dt)

    def stop(self) -> None:
        try:
            self.actuator.stop()
        finally:
            if not self.recorder.closed:
                self.recorder.add_command(np.zeros(self.num_inputs), 0.0, kind="stop")
