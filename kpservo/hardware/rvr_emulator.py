"""A fake Sphero RVR+ on a pseudo-terminal, for testing the real SDK client without a robot.

It speaks the RVR's serial API protocol, written here from the packet format that
``sphero_sdk.common.protocol`` (sphero-sdk 0.3.4) encodes and decodes:

    SOP 0x8D | escape(flags [target] [source] did cid seq [err] payload.. checksum) | EOP 0xD8

- escaping: 0x8D, 0xD8 and 0xAB inside a packet become 0xAB followed by 0x05, 0x50, 0x23;
- checksum: ``~sum(bytes before it) & 0xFF``, so all unescaped bytes sum to 0xFF (mod 256);
- flags: 0x01 is-response, 0x02 requests-response, 0x04 response-only-on-error, 0x08
  is-activity, 0x10 has-target, 0x20 has-source (target byte before source byte), 0x80 more
  flags (unsupported, as in the SDK); responses carry an error byte after ``seq``;
- multi-byte values are big-endian (floats IEEE-754 single).

The emulated robot integrates a differential drive (exact arc of the unicycle between commands)
from ``raw_motors`` (0x16/0x01), ``drive_tank_si_units`` (0x16/0x32) and ``drive_rc_si_units``
(0x16/0x34: yaw rate deg/s, positive = counter-clockwise seen from above, i.e. a left turn;
linear m/s), answers ``echo``, ``wake``/``sleep``, battery percentage / voltage state and the
main application version, and like the firmware stops on its own when no drive command arrives
for ``command_timeout_s`` (2 s on the real robot). Drive commands are ignored until the robot
is woken, so a driver that forgets ``wake`` is caught. Pose: x forward at heading 0, y to the
left, heading counter-clockwise (radians).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable

SOP, EOP, ESC = 0x8D, 0xD8, 0xAB
_ESCAPE = {SOP: 0x05, EOP: 0x50, ESC: 0x23}
_UNESCAPE = {v: k for k, v in _ESCAPE.items()}


class Flag(enum.IntFlag):
    IS_RESPONSE = 0x01
    REQUESTS_RESPONSE = 0x02
    REQUESTS_ERROR_RESPONSE = 0x04
    IS_ACTIVITY = 0x08
    HAS_TARGET = 0x10
    HAS_SOURCE = 0x20
    HAS_MORE_FLAGS = 0x80


class ErrorCode(enum.IntEnum):
    SUCCESS = 0x00
    BAD_DID = 0x01
    BAD_CID = 0x02
    NOT_YET_IMPLEMENTED = 0x03
    RESTRICTED = 0x04
    BAD_DATA_LENGTH = 0x05
    FAILED = 0x06
    BAD_DATA_VALUE = 0x07
    BUSY = 0x08
    BAD_TID = 0x09
    TARGET_UNAVAILABLE = 0x0A


class ProtocolError(ValueError):
    """A malformed packet (bad escape, checksum, length or flags)."""


@dataclasses.dataclass(frozen=True)
class Packet:
    """One API packet. ``err`` is set exactly for responses (``flags & IS_RESPONSE``)."""

    flags: int
    did: int
    cid: int
    seq: int
    target: int | None = None
    source: int | None = None
    err: int | None = None
    payload: bytes = b""

    @property
    def is_response(self) -> bool:
        return bool(self.flags & Flag.IS_RESPONSE)

    @property
    def requests_response(self) -> bool:
        return bool(self.flags & Flag.REQUESTS_RESPONSE)

    @property
    def error_response_only(self) -> bool:
        return bool(self.flags & Flag.REQUESTS_ERROR_RESPONSE)


def escape(body: bytes) -> bytes:
    out = bytearray()
    for b in body:
        if b in _ESCAPE:
            out += bytes((ESC, _ESCAPE[b]))
        else:
            out.append(b)
    return bytes(out)


def unescape(data: bytes) -> bytes:
    out = bytearray()
    it = iter(data)
    for b in it:
        if b == ESC:
            nxt = next(it, None)
            if nxt not in _UNESCAPE:
                raise ProtocolError(f"bad escape sequence 0xab {nxt!r}")
            out.append(_UNESCAPE[nxt])
        elif b in (SOP, EOP):
            raise ProtocolError(f"unescaped framing byte 0x{b:02x} inside a packet")
        else:
            out.append(b)
    return bytes(out)


def encode(p: Packet) -> bytes:
    """Packet -> framed bytes on the wire (SOP ... EOP)."""
    flags = p.flags
    if p.target is not None:
        flags |= Flag.HAS_TARGET
    if p.source is not None:
        flags |= Flag.HAS_SOURCE
    if p.err is not None:
        flags |= Flag.IS_RESPONSE
    if flags & Flag.HAS_MORE_FLAGS:
        raise ProtocolError("extended flags are not supported")
    body = bytearray([int(flags)])
    if p.target is not None:
        body.append(p.target)
    if p.source is not None:
        body.append(p.source)
    body += bytes((p.did, p.cid, p.seq))
    if flags & Flag.IS_RESPONSE:
        body.append(0 if p.err is None else int(p.err))
    body += p.payload
    body.append((~sum(body)) & 0xFF)
    return bytes((SOP,)) + escape(bytes(body)) + bytes((EOP,))


def decode(frame: bytes) -> Packet:
    """The escaped bytes between SOP and EOP (exclusive) -> Packet. Raises ProtocolError."""
    body = unescape(frame)
    if len(body) < 5:
        raise ProtocolError(f"packet too short ({len(body)} bytes)")
    if sum(body) & 0xFF != 0xFF:
        raise ProtocolError(f"bad checksum (sum 0x{sum(body) & 0xFF:02x})")
    flags = body[0]
    if flags & Flag.HAS_MORE_FLAGS:
        raise ProtocolError("extended flags are not supported")
    i = 1
    target = source = err = None
    if flags & Flag.HAS_TARGET:
        target, i = body[i], i + 1
    if flags & Flag.HAS_SOURCE:
        source, i = body[i], i + 1
    n_hdr = 3 + (1 if flags & Flag.IS_RESPONSE else 0)
    if len(body) - 1 - i < n_hdr:
        raise ProtocolError("packet too short for its header")
    did, cid, seq = body[i], body[i + 1], body[i + 2]
    i += 3
    if flags & Flag.IS_RESPONSE:
        err, i = body[i], i + 1
    return Packet(flags, did, cid, seq, target, source, err, bytes(body[i:-1]))


class FrameSplitter:
    """Cuts a byte stream into escaped frames; bytes before a SOP are dropped."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        frames = []
        while True:
            try:
                start = self._buf.index(SOP)
            except ValueError:
                self._buf.clear()
                return frames
            del self._buf[:start]
            try:
                end = self._buf.index(EOP)
            except ValueError:
                return frames
            frame = bytes(self._buf[1:end])
            del self._buf[: end + 1]
            # A SOP inside means the earlier packet was cut short: keep only the newest start.
            if SOP in frame:
                frame = frame[frame.rindex(SOP) + 1 :]
            frames.append(frame)


# Device / command ids of the RVR API (sphero_sdk.common.enums; 0x16/0x32 and 0x34 are from
# Sphero's later public API definition 0x16-driving.json).
DID_API, DID_SYSTEM, DID_POWER, DID_DRIVE = 0x10, 0x11, 0x13, 0x16
CMD_NAMES = {
    (DID_API, 0x00): "echo",
    (DID_SYSTEM, 0x00): "get_main_application_version",
    (DID_POWER, 0x01): "sleep",
    (DID_POWER, 0x0D): "wake",
    (DID_POWER, 0x10): "get_battery_percentage",
    (DID_POWER, 0x17): "get_battery_voltage_state",
    (DID_DRIVE, 0x01): "raw_motors",
    (DID_DRIVE, 0x06): "reset_yaw",
    (DID_DRIVE, 0x32): "drive_tank_si_units",
    (DID_DRIVE, 0x34): "drive_rc_si_units",
}
DRIVE_COMMANDS = ("raw_motors", "drive_tank_si_units", "drive_rc_si_units")


@dataclasses.dataclass(frozen=True)
class ReceivedCommand:
    """One command the emulator received. ``args`` decoded per command; ``ignored`` if asleep."""

    t: float  # time.monotonic() at arrival, seconds
    name: str
    did: int
    cid: int
    seq: int
    target: int | None
    args: dict
    ignored: bool = False


@dataclasses.dataclass(frozen=True)
class RVRState:
    """Emulated robot state. x, y metres (x forward at heading 0, y left); heading rad, CCW."""

    t: float
    x: float
    y: float
    heading: float
    v_left: float  # m/s
    v_right: float  # m/s
    awake: bool

    @property
    def linear(self) -> float:
        return 0.5 * (self.v_left + self.v_right)


class EmulatedRVR:
    """A differential-drive RVR+ behind a pseudo-terminal; ``port`` is the path a client opens.

    Args:
        track_width_m: distance between the tread centre lines (nominal).
        battery_percentage: reported by ``get_battery_percentage``.
        command_timeout_s: firmware drive timeout (None = never); the real robot uses 2 s.
        raw_full_scale_m_s: tread speed for raw-motor speed 255 (nominal; PWM on the robot).
        max_linear_m_s, max_yaw_rate_deg_s: saturation of ``drive_rc_si_units`` (±2 m/s and
            ±624 °/s per Sphero's SDK documentation).
    """

    def __init__(
        self,
        *,
        track_width_m: float = 0.155,
        battery_percentage: int = 87,
        command_timeout_s: float | None = 2.0,
        raw_full_scale_m_s: float = 1.555,
        max_linear_m_s: float = 2.0,
        max_yaw_rate_deg_s: float = 624.0,
        firmware_version: tuple[int, int, int] = (9, 1, 0),
    ) -> None:
        if track_width_m <= 0:
            raise ValueError(f"track_width_m must be positive, got {track_width_m}")
        self.track_width_m = float(track_width_m)
        self.battery_percentage = int(battery_percentage)
        self.command_timeout_s = command_timeout_s
        self.raw_full_scale_m_s = float(raw_full_scale_m_s)
        self.max_linear_m_s = float(max_linear_m_s)
        self.max_yaw_rate_deg_s = float(max_yaw_rate_deg_s)
        self.firmware_version = firmware_version
        self.commands: list[ReceivedCommand] = []
        self.bad_packets = 0
        self._lock = threading.Lock()
        self._x = self._y = self._heading = 0.0
        self._vl = self._vr = 0.0
        self._awake = False
        self._t = time.monotonic()
        self._drive_t: float | None = None
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line discipline: bytes pass unchanged
        self.port = os.ttyname(self._slave)
        self._splitter = FrameSplitter()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="rvr-emulator", daemon=True)
        self._thread.start()

    # -- public ---------------------------------------------------------------------------
    def state(self) -> RVRState:
        with self._lock:
            self._advance(time.monotonic())
            return RVRState(
                self._t, self._x, self._y, self._heading, self._vl, self._vr, self._awake
            )

    def commands_named(self, *names: str) -> list[ReceivedCommand]:
        with self._lock:
            return [c for c in self.commands if c.name in names]

    def wait_for(self, predicate: Callable[[EmulatedRVR], bool], timeout: float) -> bool:
        """Poll ``predicate(self)`` until true or ``timeout`` seconds pass; returns the outcome."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self):
                return True
            time.sleep(0.005)
        return predicate(self)

    def close(self) -> None:
        self._closing.set()
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> EmulatedRVR:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- kinematics -----------------------------------------------------------------------
    def _advance(self, now: float) -> None:
        """Integrate the pose from self._t to now (lock held); honours the firmware timeout."""
        if now <= self._t:
            return
        t_end = now
        expired = False
        if self.command_timeout_s is not None and self._drive_t is not None:
            t_exp = self._drive_t + self.command_timeout_s
            if t_exp < now:
                t_end, expired = max(t_exp, self._t), True
        dt = t_end - self._t
        v = 0.5 * (self._vl + self._vr)
        w = (self._vr - self._vl) / self.track_width_m
        th = self._heading
        # Exact unicycle arc over dt at constant (v, w) (standard result; chord form for w=0).
        if abs(w) > 1e-9:
            self._x += v / w * (math.sin(th + w * dt) - math.sin(th))
            self._y -= v / w * (math.cos(th + w * dt) - math.cos(th))
        else:
            self._x += v * dt * math.cos(th)
            self._y += v * dt * math.sin(th)
        self._heading = th + w * dt
        self._t = now
        if expired:
            self._vl = self._vr = 0.0
            self._drive_t = None

    def _set_wheels(self, now: float, vl: float, vr: float) -> None:
        self._advance(now)
        self._vl, self._vr = vl, vr
        self._drive_t = now

    # -- serving --------------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._closing.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.02)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:  # EIO while no client holds the slave open
                time.sleep(0.01)
                continue
            for frame in self._splitter.feed(data):
                try:
                    packet = decode(frame)
                except ProtocolError:
                    self.bad_packets += 1
                    continue
                reply = self._handle(packet)
                if reply is not None:
                    self._write(encode(reply))

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._master, view)
            view = view[n:]

    def _handle(self, p: Packet) -> Packet | None:
        if p.is_response:
            return None
        now = time.monotonic()
        name = CMD_NAMES.get((p.did, p.cid), f"unknown_0x{p.did:02x}_0x{p.cid:02x}")
        err, out, args, ignored = ErrorCode.SUCCESS, b"", {}, False
        try:
            with self._lock:
                args, out, ignored = self._execute(name, p.payload, now)
        except KeyError:
            err = ErrorCode.BAD_CID if p.did in {d for d, _ in CMD_NAMES} else ErrorCode.BAD_DID
        except (struct.error, ValueError):
            err = ErrorCode.BAD_DATA_LENGTH
        with self._lock:
            self.commands.append(
                ReceivedCommand(now, name, p.did, p.cid, p.seq, p.target, args, ignored)
            )
        if not p.requests_response or (p.error_response_only and err == ErrorCode.SUCCESS):
            return None
        # The reply comes from the node that was addressed and goes back to the sender.
        return Packet(
            int(Flag.IS_RESPONSE),
            p.did,
            p.cid,
            p.seq,
            target=p.source,
            source=p.target,
            err=int(err),
            payload=out if err == ErrorCode.SUCCESS else b"",
        )

    def _execute(self, name: str, payload: bytes, now: float) -> tuple[dict, bytes, bool]:
        """Run one command (lock held) -> (decoded args, response payload, ignored)."""
        if name == "echo":
            return {"data": list(payload)}, payload, False
        if name == "get_main_application_version":
            return {}, struct.pack(">HHH", *self.firmware_version), False
        if name == "wake":
            self._advance(now)
            self._awake = True
            return {}, b"", False
        if name == "sleep":
            self._set_wheels(now, 0.0, 0.0)
            self._awake = False
            return {}, b"", False
        if name == "get_battery_percentage":
            return {}, struct.pack(">B", self.battery_percentage), False
        if name == "get_battery_voltage_state":
            return {}, struct.pack(">B", 1), False  # 1 = ok
        if name == "reset_yaw":
            self._advance(now)
            self._heading = 0.0
            return {}, b"", False
        if name == "raw_motors":
            lm, ls, rm, rs = struct.unpack(">BBBB", payload)
            args = {"left_mode": lm, "left_speed": ls, "right_mode": rm, "right_speed": rs}

            def tread(mode: int, speed: int) -> float:
                sign = {0: 0.0, 1: 1.0, 2: -1.0}[mode]
                return sign * speed / 255.0 * self.raw_full_scale_m_s

            vl, vr = tread(lm, ls), tread(rm, rs)
        elif name == "drive_tank_si_units":
            vl, vr = struct.unpack(">ff", payload)
            args = {"left_velocity": vl, "right_velocity": vr}
        elif name == "drive_rc_si_units":
            yaw_deg, lin, flags = struct.unpack(">ffB", payload)
            args = {"yaw_angular_velocity": yaw_deg, "linear_velocity": lin, "flags": flags}
            lin = min(max(lin, -self.max_linear_m_s), self.max_linear_m_s)
            yaw_deg = min(max(yaw_deg, -self.max_yaw_rate_deg_s), self.max_yaw_rate_deg_s)
            w = math.radians(yaw_deg)
            half = 0.5 * w * self.track_width_m
            vl, vr = lin - half, lin + half
        else:
            raise KeyError(name)
        if not self._awake:
            return args, b"", True
        self._set_wheels(now, vl, vr)
        return args, b"", False


def is_zero_drive(c: ReceivedCommand) -> bool:
    """True for a drive command that commands both treads to rest."""
    a = c.args
    if c.name == "drive_rc_si_units":
        return a["linear_velocity"] == 0.0 and a["yaw_angular_velocity"] == 0.0
    if c.name == "drive_tank_si_units":
        return a["left_velocity"] == 0.0 and a["right_velocity"] == 0.0
    if c.name == "raw_motors":
        return (a["left_mode"] == 0 or a["left_speed"] == 0) and (
            a["right_mode"] == 0 or a["right_speed"] == 0
        )
    return False
