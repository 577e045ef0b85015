"""Hypothesis fuzzing of the CAN-side decoders: the DBC decoder, the SLCAN line parser, and the firmware input."""

from __future__ import annotations

import math

from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_bridge.emulator.firmware import Firmware, State
from firmware_bridge.emulator.slcan import SlcanDevice
from firmware_bridge.protocol import Frame, ProtocolError, choice, decode, encode, message

any_frame = st.builds(Frame, st.integers(0, 0x7FF), st.binary(max_size=8))


def _defined_bits(msg) -> int:
    mask = 0
    for sig in msg.signals:
        mask |= ((1 << sig.length) - 1) << sig.start
    return mask


@settings(max_examples=500, deadline=None)
@given(any_frame)
def test_decode_accepts_exactly_the_table_or_raises_protocol_error(f: Frame) -> None:
    try:
        d = decode(f)
    except ProtocolError:
        return
    msg = message(d.name)
    assert len(f.data) == msg.length and f.arbitration_id & ~0xF == msg.frame_id
    if any(isinstance(v, float) and math.isnan(v) for v in d.signals.values()):
        return
    again = msg.encode(d.signals, scaling=True, strict=False) if msg.signals else b""
    mask = _defined_bits(msg)
    assert int.from_bytes(again, "little") & mask == int.from_bytes(f.data, "little") & mask


@settings(max_examples=300, deadline=None)
@given(st.lists(any_frame, max_size=30))
def test_random_frames_never_crash_the_firmware_or_move_it_without_a_valid_command(frames: list[Frame]) -> None:
    fw = Firmware(1, 0.0)
    fw.handle(encode("CONTROL", 1, Action=choice("CONTROL", "Action", "ARM")), 0.0)
    wheel_cmd = message("WHEEL_CMD").frame_id
    for k, f in enumerate(frames):
        before = list(fw._targets)
        fw.handle(f, 0.001 * k)
        valid_cmd = f.arbitration_id in (wheel_cmd | 1,) and len(f.data) == 8
        if not valid_cmd:
            assert fw._targets == before or fw.state is not State.ARMED


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80), any_frame)
def test_slcan_parser_resynchronises_at_the_next_line(noise: bytes, f: Frame) -> None:
    dev = SlcanDevice()
    dev.feed(b"O\r")
    reply, _ = dev.feed(b"#" + noise.replace(b"\r", b"") + b"\r")  # a garbage line, ended by CR
    assert reply == b"\a" and dev.bad_lines == 1
    _, frames = dev.feed(SlcanDevice.encode(f))
    assert frames == [f]


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="t0123456789abcdefABCDEF-+ xz", max_size=24))
@example("021")  # too short: no length digit
@example("-218" + "00" * 8)  # a sign in the id
@example("0218" + "0011223344556677")  # well formed
@example("0219" + "00" * 9)  # nine bytes
def test_slcan_t_lines_give_a_frame_only_when_well_formed(body: str) -> None:
    """A short or malformed t-line (`t021`, `t-21...`) is a bad line, never an exception or a negative id."""
    dev = SlcanDevice()
    dev.feed(b"O\r")
    line = "t" + body
    reply, frames = dev.feed(line.encode() + b"\r")
    hexd = set("0123456789abcdefABCDEF")
    ok = len(line) >= 5 and set(line[1:4]) <= hexd and line[4] in "012345678"
    ok = ok and len(line) == 5 + 2 * int(line[4]) and set(line[5:]) <= hexd
    if ok:
        assert reply == b"z\r" and frames == [Frame(int(line[1:4], 16), bytes.fromhex(line[5:]))]
    else:
        assert reply == b"\a" and frames == [] and dev.bad_lines == 1


def test_slcan_sends_nothing_while_the_channel_is_closed() -> None:
    """Lawicel: a t-line transmits only on an open channel (O); before it, and after C, it is refused with BELL."""
    dev = SlcanDevice()
    line = SlcanDevice.encode(Frame(0x021, bytes(8)))
    assert dev.feed(line) == (b"\a", [])
    dev.feed(b"O\r")
    assert dev.feed(line) == (b"z\r", [Frame(0x021, bytes(8))])
    dev.feed(b"C\r")
    assert dev.feed(line) == (b"\a", [])
