"""Our RVR packet codec against sphero-sdk's own Message encoder/decoder (the reference)."""

from __future__ import annotations

import os
import select
import struct
import time
import tty

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

sdk_protocol = pytest.importorskip("sphero_sdk.common.protocol")

from kpservo.hardware.rvr_emulator import (  # noqa: E402
    EmulatedRVR,
    FrameSplitter,
    Packet,
    ProtocolError,
    decode,
    encode,
)

Message = sdk_protocol.Message

byte = st.integers(0, 255)
# Bias payloads towards the three bytes that must be escaped.
payload = st.lists(st.one_of(byte, st.sampled_from([0x8D, 0xD8, 0xAB])), max_size=24).map(bytes)


def _sdk_command(did, cid, seq, target, body, requests_response):
    m = Message()
    m.did, m.cid, m.seq = did, cid, seq
    if target is not None:
        m.target = target
    m.is_activity = True
    m.requests_response = requests_response
    m.pack_bytes(bytearray(body))
    return bytes(m.serialise())


@settings(max_examples=200, deadline=None)
@given(byte, byte, byte, st.one_of(st.none(), byte), payload, st.booleans())
def test_sdk_commands_decode(did, cid, seq, target, body, rr):
    p = decode(_sdk_command(did, cid, seq, target, body, rr)[1:-1])
    assert (p.did, p.cid, p.seq, p.target, p.payload) == (did, cid, seq, target, body)
    assert p.requests_response == rr and not p.is_response and p.err is None


@settings(max_examples=200, deadline=None)
@given(byte, byte, byte, byte, st.integers(0, 10), payload)
def test_our_responses_parse_in_sdk(did, cid, seq, source, err, body):
    wire = encode(Packet(0x01, did, cid, seq, source=source, err=err, payload=body))
    m = Message.from_buffer(bytearray(wire))
    assert m.is_response and (m.did, m.cid, m.seq, m.source) == (did, cid, seq, source)
    assert int(m.err) == err and bytes(m.unpack_bytes()) == body


@settings(max_examples=100, deadline=None)
@given(byte, byte, byte, st.one_of(st.none(), byte), payload, st.booleans())
def test_encoding_matches_sdk_bytes(did, cid, seq, target, body, rr):
    flags = 0x08 | (0x02 if rr else 0)
    ours = encode(Packet(flags, did, cid, seq, target=target, payload=body))
    assert ours == _sdk_command(did, cid, seq, target, body, rr)


def test_corruption_is_rejected():
    wire = bytearray(encode(Packet(0x0A, 0x13, 0x10, 5, target=1)))
    wire[3] ^= 0x01
    with pytest.raises(ProtocolError, match="checksum"):
        decode(bytes(wire[1:-1]))
    with pytest.raises(ProtocolError, match="escape"):
        decode(bytes([0x0A, 0xAB, 0x11, 0x13]))
    with pytest.raises(ProtocolError, match="short"):
        decode(bytes([0xFF]))


def test_splitter_handles_fragments_and_garbage():
    a = encode(Packet(0x0A, 0x13, 0x10, 1, target=1, payload=b"\x8d\xd8"))
    b = encode(Packet(0x08, 0x16, 0x34, 2, target=2))
    stream = b"\x00\x11" + a + b
    sp = FrameSplitter()
    frames = []
    for i in range(len(stream)):  # one byte at a time
        frames += sp.feed(stream[i : i + 1])
    assert [decode(f).seq for f in frames] == [1, 2]
    assert decode(frames[0]).payload == b"\x8d\xd8"


def _exchange(fd, packet: Packet, expect_reply: bool) -> Packet | None:
    os.write(fd, encode(packet))
    if not expect_reply:
        return None
    sp, deadline = FrameSplitter(), time.monotonic() + 2.0
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.05)
        if r:
            frames = sp.feed(os.read(fd, 1024))
            if frames:
                return decode(frames[0])
    raise AssertionError("no reply from the emulator")


def test_emulator_answers_only_when_asked_and_ignores_drive_while_asleep():
    with EmulatedRVR(command_timeout_s=None) as emu:
        fd = os.open(emu.port, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(fd)
        try:
            rc = struct.pack(">ffB", 0.0, 0.25, 0)  # yaw °/s, m/s, flags
            _exchange(fd, Packet(0x18, 0x16, 0x34, 1, target=2, payload=rc), False)
            assert emu.wait_for(lambda e: len(e.commands) == 1, 1.0)
            assert emu.commands[0].ignored and emu.state().linear == 0.0
            # Unknown command with a response requested -> error response, same seq.
            r = _exchange(fd, Packet(0x1A, 0x16, 0x7F, 9, target=2), True)
            assert r.is_response and r.seq == 9 and r.err == 0x02 and r.source == 2
            # Wake without a response, then drive.
            _exchange(fd, Packet(0x18, 0x13, 0x0D, 2, target=1), False)
            _exchange(fd, Packet(0x18, 0x16, 0x34, 3, target=2, payload=rc), False)
            assert emu.wait_for(lambda e: e.state().linear == pytest.approx(0.25), 1.0)
            # Battery with a response.
            r = _exchange(fd, Packet(0x1A, 0x13, 0x10, 4, target=1), True)
            assert r.err == 0 and r.payload == bytes([emu.battery_percentage])
            # 'Response only on error' and success -> no reply; a later request still answers.
            _exchange(fd, Packet(0x1E, 0x13, 0x0D, 5, target=1), False)
            r = _exchange(fd, Packet(0x1A, 0x10, 0x00, 6, target=1, payload=b"\x01\x8d"), True)
            assert r.seq == 6 and r.payload == b"\x01\x8d"
        finally:
            os.close(fd)


def test_emulator_firmware_timeout_stops_robot():
    with EmulatedRVR(command_timeout_s=0.1) as emu:
        fd = os.open(emu.port, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(fd)
        try:
            _exchange(fd, Packet(0x18, 0x13, 0x0D, 1, target=1), False)
            rc = struct.pack(">ffB", 0.0, 0.5, 0)
            _exchange(fd, Packet(0x18, 0x16, 0x34, 2, target=2, payload=rc), False)
            assert emu.wait_for(lambda e: len(e.commands) == 2, 1.0)
            time.sleep(0.3)
            s = emu.state()
            assert s.linear == 0.0
            assert s.x == pytest.approx(0.5 * 0.1, abs=1e-9)
        finally:
            os.close(fd)
