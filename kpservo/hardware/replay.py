"""Replay a folder written by :class:`~kpservo.hardware.recording.Recorder` as an RGBDSource.

Opening validates the whole recording: the manifest and intrinsics parse, every line of
``frames.jsonl`` parses, and every image it names exists with the CRC32 that was recorded (so
truncated or altered files are found before the first frame, not half-way through a run). A
recording whose manifest says ``complete: false`` is the record of a killed run: its last line
may lack its newline and is then dropped, and it replays up to its last complete frame. A
*complete* recording with such a line, or with fewer frames or commands than its manifest
counts, is refused. Every field the writer puts in the manifest and in each line must be there
with its JSON type (a wrongly typed or renamed field is corruption, not a default), and, from
format version 2, with the ``crc32`` of its canonical form (so a changed digit inside a number
is refused too; version-1 recordings, which have no such field, still replay).
"""

from __future__ import annotations

import json
import math
import os
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kpservo.hardware.recording import FORMAT, READABLE_VERSIONS, canonical_json
from kpservo.lens import Distortion
from kpservo.rgbd import DEPTH_SCALE_M, Intrinsics, RGBDFrame, mm_to_depth


class RecordingError(ValueError):
    """A recording folder that cannot be replayed; the message names the file and the problem."""


class EndOfRecording(EOFError):
    """``capture()`` past the last frame of a non-looping replay."""


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    """A JSON number. NaN and inf pass: a run may have recorded such a command or timestamp,
    and the record of a faulty run must stay readable."""
    return isinstance(v, int | float) and not isinstance(v, bool)


# What the Recorder writes: field -> (check, what the message says it must be).
_INT = (_is_int, "an integer")
_NUMBER = (_is_number, "a number")
_POSITIVE = (lambda v: _is_number(v) and 0 < v < math.inf, "a positive finite number")
_STR = (lambda v: isinstance(v, str), "a string")
_MANIFEST_FIELDS = {
    "complete": (lambda v: isinstance(v, bool), "true or false"),
    "num_frames": _INT,
    "num_commands": _INT,
    "created_unix": _NUMBER,
    "rgb_format": (lambda v: v in ("png", "jpg"), "'png' or 'jpg'"),
    "depth_scale_m": (lambda v: v == DEPTH_SCALE_M, f"{DEPTH_SCALE_M} (millimetres)"),
    "meta": (lambda v: isinstance(v, dict), "an object"),
}
_FRAME_FIELDS = {"index": _INT, "timestamp": _NUMBER, "source_index": _INT, "rgb": _STR,
                 "depth": _STR, "rgb_crc32": _INT, "depth_crc32": _INT}  # fmt: skip
_COMMAND_FIELDS = {
    "index": _INT,
    "timestamp": _NUMBER,
    "u": (lambda v: isinstance(v, list) and all(_is_number(x) for x in v), "a list of numbers"),
    "dt": _NUMBER,
    "kind": (lambda v: v in ("apply", "stop"), "'apply' or 'stop'"),
    "frame": (lambda v: _is_int(v) and v >= -1, "an integer >= -1"),
}


def _check_crc(where: str, rec: dict, version: int) -> None:
    """From version 2 every document carries the CRC32 of its canonical form."""
    if version < 2:
        return
    crc = rec.get("crc32")
    if not _is_int(crc):
        raise RecordingError(f"{where}: no crc32 field (format version {version} writes one)")
    if zlib.crc32(canonical_json(rec)) != crc:
        raise RecordingError(f"{where}: corrupt (its content does not match its crc32)")


def _check_fields(where: str, rec: dict, fields: dict) -> None:
    """Refuse a record (``where``: file and line) that lacks a field or holds a wrong value."""
    missing = sorted(fields.keys() - rec.keys())
    if missing:
        raise RecordingError(f"{where} lacks required fields {missing}")
    for key, (ok, what) in fields.items():
        if not ok(rec[key]):
            raise RecordingError(f"{where}: {key} is {rec[key]!r}, must be {what}")


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise RecordingError(f"{path}: missing")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RecordingError(f"{path}: not valid JSON ({e})") from e


def read_jsonl(path: Path, *, allow_partial_tail: bool) -> tuple[list[dict], bool]:
    """Lines of a JSON-lines file -> (records, had_partial_tail).

    A last line without its newline is what a kill mid-append leaves: dropped when
    ``allow_partial_tail``, an error otherwise. Any other bad line is an error naming its number.
    """
    if not path.is_file():
        raise RecordingError(f"{path}: missing")
    data = path.read_bytes()
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    records = []
    for n, raw in enumerate(lines, start=1):
        try:
            rec = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise RecordingError(f"{path}: line {n} is not valid JSON ({e})") from e
        if not isinstance(rec, dict):
            raise RecordingError(f"{path}: line {n} is not a JSON object")
        records.append(rec)
    if tail and not allow_partial_tail:
        raise RecordingError(
            f"{path}: truncated: line {len(lines) + 1} has no newline, although the manifest "
            "says the recording is complete"
        )
    return records, bool(tail)


class ReplaySource:
    """A recorded run as an :class:`~kpservo.pipeline.protocols.RGBDSource`.

    Args:
        path: the run folder.
        loop: start again after the last frame (timestamps keep increasing by one period
            per frame); otherwise ``capture()`` past the end raises :class:`EndOfRecording`.
        verify: check every image's CRC32 on opening (cheap; off only for huge recordings).

    Attributes:
        frames_meta: the parsed ``frames.jsonl`` records, one per replayable frame.
        commands: the parsed ``commands.jsonl`` records (a killed run's partial tail dropped).
        complete: False for the recording of a killed run.
        manifest: the parsed manifest.
    """

    def __init__(self, path: str | os.PathLike, *, loop: bool = False, verify: bool = True):
        self.path = Path(path)
        if not self.path.is_dir():
            raise RecordingError(f"{self.path}: not a recording folder (no such directory)")
        mpath = self.path / "manifest.json"
        m = _read_json(mpath)
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise RecordingError(f"{mpath}: not a {FORMAT} manifest")
        if not _is_int(m.get("version")) or m["version"] not in READABLE_VERSIONS:
            raise RecordingError(
                f"{mpath}: version {m.get('version')!r}, expected one of {READABLE_VERSIONS}"
            )
        self.version = v = m["version"]
        _check_crc(str(mpath), m, v)
        _check_fields(str(mpath), m, _MANIFEST_FIELDS)
        self.manifest = m
        self.complete = m["complete"]
        self._intrinsics_path = self.path / "intrinsics.json"
        self._intrinsics = self._read_intrinsics(self._intrinsics_path, v)
        fpath = self.path / "frames.jsonl"
        cpath = self.path / "commands.jsonl"
        frames, _ = read_jsonl(fpath, allow_partial_tail=not self.complete)
        self.commands, _ = read_jsonl(cpath, allow_partial_tail=not self.complete)
        # A kill between a line append and the manifest update leaves lines more; never fewer.
        counted = [(fpath, frames, "frame", m["num_frames"]),
                   (cpath, self.commands, "command", m["num_commands"])]  # fmt: skip
        for lpath, lines, what, n_manifest in counted:
            if len(lines) < n_manifest or (self.complete and len(lines) != n_manifest):
                raise RecordingError(
                    f"{lpath}: truncated: {len(lines)} {what} lines, manifest counts "
                    f"{n_manifest} ({mpath})"
                )
        for n, rec in enumerate(frames):
            _check_crc(f"{fpath}: line {n + 1}", rec, v)
            _check_fields(f"{fpath}: line {n + 1}", rec, _FRAME_FIELDS)
            if rec["index"] != n:
                raise RecordingError(f"{fpath}: line {n + 1} has index {rec['index']}, not {n}")
            if verify:
                for key in ("rgb", "depth"):
                    self._check_file(rec, key, f"{fpath} line {n + 1}")
        for n, rec in enumerate(self.commands):
            _check_crc(f"{cpath}: line {n + 1}", rec, v)
            _check_fields(f"{cpath}: line {n + 1}", rec, _COMMAND_FIELDS)
            if rec["index"] != n:
                raise RecordingError(f"{cpath}: line {n + 1} has index {rec['index']}, not {n}")
        if not frames:
            raise RecordingError(f"{fpath}: the recording holds no complete frame")
        self.frames_meta = frames
        self.loop = loop
        self._next = 0
        ts = [float(r["timestamp"]) for r in frames]
        self._period = (ts[-1] - ts[0]) / (len(ts) - 1) if len(ts) > 1 else 0.0
        self._span = ts[-1] - ts[0] + self._period

    # -- RGBDSource -----------------------------------------------------------------------
    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def capture(self) -> RGBDFrame:
        """The next frame; raises EndOfRecording after the last one unless ``loop``."""
        n = len(self.frames_meta)
        if self._next >= n and not self.loop:
            raise EndOfRecording(f"{self.path}: end of recording after {n} frames")
        lap, i = divmod(self._next, n)
        frame = self.frame(i)
        self._next += 1
        if lap:
            frame = RGBDFrame(
                frame.rgb,
                frame.depth,
                frame.intrinsics,
                frame.timestamp + lap * self._span,
                lap * n + i,
            )
        return frame

    def close(self) -> None:
        pass

    # -- extras ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.frames_meta)

    def __iter__(self):
        """Frames from the current position to the end (one lap, even when looping)."""
        while self._next < len(self.frames_meta):
            yield self.capture()

    def rewind(self) -> None:
        self._next = 0

    def frame(self, i: int) -> RGBDFrame:
        """Frame ``i`` (0-based) of the recording, decoded."""
        rec = self.frames_meta[i]
        h, w = self._intrinsics.height, self._intrinsics.width
        bgr = self._imread(rec, "rgb", cv2.IMREAD_COLOR)
        dmm = self._imread(rec, "depth", cv2.IMREAD_UNCHANGED)
        if bgr.shape != (h, w, 3) or bgr.dtype != np.uint8:
            raise RecordingError(
                f"{self.path / rec['rgb']}: {bgr.shape} {bgr.dtype}, not ({h}, {w}, 3) uint8 "
                f"as {self._intrinsics_path} says"
            )
        if dmm.shape != (h, w) or dmm.dtype != np.uint16:
            raise RecordingError(
                f"{self.path / rec['depth']}: {dmm.shape} {dmm.dtype}, not ({h}, {w}) uint16 "
                f"as {self._intrinsics_path} says"
            )
        return RGBDFrame(
            np.ascontiguousarray(bgr[..., ::-1]),
            mm_to_depth(dmm),
            self._intrinsics,
            float(rec["timestamp"]),
            int(rec["index"]),
        )

    # -- internals ------------------------------------------------------------------------
    def _read_intrinsics(self, path: Path, version: int) -> Intrinsics:
        d = _read_json(path)
        if not isinstance(d, dict):
            raise RecordingError(f"{path}: bad intrinsics (not a JSON object)")
        _check_crc(str(path), d, version)
        _check_fields(str(path), d, {"fx": _POSITIVE, "fy": _POSITIVE, "cx": _NUMBER,
                                     "cy": _NUMBER, "width": _INT, "height": _INT})  # fmt: skip
        # The lens keys came later: a file without them is a pinhole recording.
        coeffs = d.get("distortion", [])
        if not (isinstance(coeffs, list) and all(_is_number(c) for c in coeffs)):
            raise RecordingError(f"{path}: distortion is {coeffs!r}, must be a list of numbers")
        try:
            lens = Distortion(d.get("distortion_model", "brown_conrady"), tuple(coeffs))
        except ValueError as e:
            raise RecordingError(f"{path}: bad distortion ({e})") from e
        try:
            intr = Intrinsics(
                float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                d["width"], d["height"], lens,
            )  # fmt: skip
        except ValueError as e:
            raise RecordingError(f"{path}: bad intrinsics ({e})") from e
        if not (-0.5 <= intr.cx <= intr.width - 0.5 and -0.5 <= intr.cy <= intr.height - 0.5):
            raise RecordingError(
                f"{path}: principal point (cx, cy) = ({intr.cx:g}, {intr.cy:g}) lies outside "
                f"the {intr.width}x{intr.height} image"
            )
        return intr

    def _check_file(self, rec: dict, key: str, named_by: str) -> None:
        p = self.path / rec[key]
        if not p.is_file():
            raise RecordingError(f"{p}: missing (frame {rec['index']}, named by {named_by})")
        if zlib.crc32(p.read_bytes()) != rec[f"{key}_crc32"]:
            raise RecordingError(f"{p}: corrupt (CRC32 differs from the one in {named_by})")

    def _imread(self, rec: dict, key: str, flags: int) -> np.ndarray:
        p = self.path / rec[key]
        buf = np.fromfile(p, dtype=np.uint8) if p.is_file() else None
        img = None if buf is None or buf.size == 0 else cv2.imdecode(buf, flags)
        if img is None:
            raise RecordingError(f"{p}: missing or not a decodable image (frame {rec['index']})")
        return img
