"""UART framing: COBS + CRC16, maximum length, resynchronisation, bad frames counted; hypothesis fuzzing."""

from __future__ import annotations

import binascii
import re
from pathlib import Path

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.framing import MAX_ENCODED, FrameDecoder, crc16, encode_frame
from firmware_bridge.protocol import Frame

frames = st.builds(Frame, st.integers(0, 0x7FF), st.binary(max_size=8))
PROTOCOL_MD = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def _wire(raw: bytes) -> bytes:
    """raw + its correct CRC16 (binascii.crc_hqx, init 0xFFFF, big-endian), COBS, delimiter."""
    return cobs.encode(raw + binascii.crc_hqx(raw, 0xFFFF).to_bytes(2, "big")) + b"\x00"


@st.composite
def bad_header_frames(draw) -> bytes:
    """A frame whose CRC is right but whose header is not: reserved bit 11 set, or a DLC other than its length."""
    ident = draw(st.integers(0, 0x7FF))
    payload = draw(st.binary(max_size=8))
    if draw(st.booleans()):  # reserved bit 11 set (a composite's draw takes no label in hypothesis 6.177)
        dlc = draw(st.sampled_from([len(payload), draw(st.integers(0, 15))]))
        word = dlc << 12 | 0x0800 | ident
    else:
        dlc = draw(st.integers(0, 15).filter(lambda n: n != len(payload)))
        word = dlc << 12 | ident
    return _wire(word.to_bytes(2, "big") + payload)


def test_crc_is_ccitt_false() -> None:
    assert crc16(b"123456789") == 0x29B1


def test_round_trip_and_delimiter_only_at_the_end() -> None:
    f = Frame(0x021, bytes([0, 0, 0x7F, 0xFF, 0, 1, 2, 0]))
    wire = encode_frame(f)
    assert wire.count(0) == 1 and wire.endswith(b"\x00")
    assert len(wire) - 1 <= MAX_ENCODED
    assert FrameDecoder().feed(wire) == [f]


def test_bad_frames_are_counted_never_returned() -> None:
    f = Frame(0x041, bytes(range(8)))
    wire = bytearray(encode_frame(f))
    wire[-2] ^= 0x01
    d = FrameDecoder()
    assert d.feed(bytes(wire)) == []
    assert d.stats.bad_crc == 1
    assert d.feed(b"\x05" * 40 + b"\x00") == [] and d.stats.too_long == 1
    assert d.feed(b"\x02\x01\x00") == [] and d.stats.too_short == 1
    assert d.feed(encode_frame(f)) == [f]
    assert d.stats.frames == 1 and d.stats.bad == 3


def test_split_across_reads() -> None:
    fs = [Frame(i, bytes([i] * (i % 9))) for i in range(20)]
    wire = b"".join(encode_frame(f) for f in fs)
    d = FrameDecoder()
    got = []
    for i in range(0, len(wire), 3):
        got += d.feed(wire[i : i + 3])
    assert got == fs


def _crc_bitwise(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def _cobs_decode(block: bytes) -> bytes | None:
    out, i = bytearray(), 0
    while i < len(block):
        code = block[i]
        if code == 0 or i + code > len(block) + (0 if code < 0xFF else 0):
            return None
        out += block[i + 1 : i + code]
        i += code
        if code < 0xFF and i < len(block):
            out.append(0)
    return bytes(out)


def _oracle(stream: bytes) -> list[Frame]:
    """An independent decoder: bitwise CRC, hand COBS, the documented limits."""
    out = []
    for block in stream.split(b"\x00")[:-1]:
        if not block or len(block) > MAX_ENCODED:
            continue
        raw = _cobs_decode(block)
        if raw is None or not 4 <= len(raw) <= 12 or _crc_bitwise(raw[:-2]) != int.from_bytes(raw[-2:], "big"):
            continue
        word = int.from_bytes(raw[:2], "big")
        if not word & 0x800 and word >> 12 == len(raw) - 4:
            out.append(Frame(word & 0x7FF, raw[2:-2]))
    return out


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(frames.map(encode_frame), bad_header_frames(), st.binary(max_size=20)), max_size=8))
def test_fuzz_random_bytes_decode_exactly_as_the_independent_oracle(parts: list[bytes]) -> None:
    stream = b"".join(parts)
    assert FrameDecoder().feed(stream) == _oracle(stream)


@settings(max_examples=300, deadline=None)
@given(frames, st.integers(0, 13 * 8 - 1))
def test_fuzz_bit_flip_accepts_only_crc_valid_frames(f: Frame, bit: int) -> None:
    wire = bytearray(encode_frame(f))
    bit %= (len(wire) - 1) * 8
    wire[bit // 8] ^= 1 << (bit % 8)
    got = FrameDecoder().feed(bytes(wire))
    assert got == _oracle(bytes(wire))
    assert f not in got


def test_bit_flips_are_rejected_almost_always() -> None:
    import random

    rng = random.Random(7)
    accepted = total = 0
    for _ in range(400):
        f = Frame(rng.randrange(0x800), bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
        wire = encode_frame(f)
        for b in range((len(wire) - 1) * 8):
            x = bytearray(wire)
            x[b // 8] ^= 1 << (b % 8)
            total += 1
            accepted += bool(FrameDecoder().feed(bytes(x)))
    assert accepted / total < 1e-3


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=60), frames, frames)
def test_fuzz_resync_within_one_frame(garbage: bytes, a: Frame, b: Frame) -> None:
    d = FrameDecoder()
    got = d.feed(garbage + encode_frame(a) + encode_frame(b))
    # whatever the garbage did to the frame right after it, the next frame decodes
    assert got[-1] == b


@settings(max_examples=200, deadline=None)
@given(frames, st.data())
def test_fuzz_truncation_drops_only_the_truncated_frame(f: Frame, data: st.DataObject) -> None:
    wire = encode_frame(f)
    cut = data.draw(st.integers(0, len(wire) - 2))
    d = FrameDecoder()
    got = d.feed(wire[:cut] + b"\x00" + wire)
    assert got == [f]


@settings(max_examples=200, deadline=None)
@given(bad_header_frames(), frames)
def test_fuzz_a_crc_valid_frame_with_a_bad_header_is_counted_as_such(wire: bytes, good: Frame) -> None:
    d = FrameDecoder()
    assert d.feed(wire) == [] == _oracle(wire)
    assert d.stats.bad_header == 1 and d.stats.bad == 1 and d.stats.frames == 0
    assert d.feed(encode_frame(good)) == [good] and d.stats.bad == 1


def test_a_dlc_short_of_the_payload_and_the_reserved_bit_are_bad_headers() -> None:
    """The two header faults on one frame each: a DLC below the payload length, and bit 11 with a right DLC."""
    for word, payload in ((0x2123, b"\x01\x02\x03"), (0x3923, b"\x01\x02\x03"), (0x4123, b"\x01\x02\x03")):
        d = FrameDecoder()
        assert d.feed(_wire(word.to_bytes(2, "big") + payload)) == []
        assert (d.stats.bad_header, d.stats.bad_crc, d.stats.bad) == (1, 0, 1), hex(word)
    assert FrameDecoder().feed(_wire(b"\x31\x23\x01\x02\x03")) == [Frame(0x123, b"\x01\x02\x03")]


def test_frames_below_four_bytes_are_too_short_even_with_a_valid_crc() -> None:
    """0-3 decoded bytes cannot hold header + CRC; 3 bytes of which the last two are the first's CRC included."""
    for raw in (b"", b"\x07", b"\x07\x08", b"\x07\x08\x09", b"\x07" + crc16(b"\x07").to_bytes(2, "big")):
        d = FrameDecoder()
        assert d.feed(cobs.encode(raw) + b"\x00") == []
        assert (d.stats.too_short, d.stats.bad) == (1, 1), raw
    assert FrameDecoder().feed(_wire(b"\x00\x05")) == [Frame(0x005, b"")], "4 bytes: an empty frame"


def test_empty_blocks_between_delimiters_are_not_frames_nor_errors() -> None:
    d = FrameDecoder()
    assert d.feed(b"\x00\x00") == [] and d.stats.bad == 0
    f = Frame(0x021, b"\x01")
    assert d.feed(b"\x00" + encode_frame(f) + b"\x00\x00") == [f]
    assert d.stats.bad == 0 and d.stats.frames == 1


@settings(max_examples=200, deadline=None)
@given(frames)
def test_fuzz_encoded_bytes_are_the_documented_layout(f: Frame) -> None:
    """hdr = DLC << 12 | id big-endian, the data, CRC-16/CCITT-FALSE of both big-endian, COBS, 0x00: byte for byte."""
    header = (len(f.data) << 12 | f.arbitration_id).to_bytes(2, "big")
    assert encode_frame(f) == _wire(header + f.data)


def test_the_uart_example_of_protocol_md_is_cobs_of_header_data_and_crc() -> None:
    """The documented WHEEL_CMD example, rebuilt from its CAN id and data with cobs and binascii alone."""
    text = PROTOCOL_MD.read_text()
    can = re.search(r"-> id 0x([0-9A-F]{3}), data `([0-9a-f ]+)`", text)
    uart = bytes.fromhex(re.search(r"on the UART is `([0-9a-f ]+)`", text).group(1))
    ident, data = int(can.group(1), 16), bytes.fromhex(can.group(2))
    assert _wire((len(data) << 12 | ident).to_bytes(2, "big") + data) == uart
    assert encode_frame(Frame(ident, data)) == uart
    assert FrameDecoder().feed(uart) == [Frame(ident, data)]


@pytest.mark.parametrize(
    "frame",
    [Frame(0x021, bytes(9)), Frame(0x800, b""), Frame(0xFFF, b"\x01"), Frame(-1, b"")],
    ids=["9-bytes", "id-0x800", "id-0xfff", "id-negative"],
)
def test_encode_refuses_what_the_header_cannot_carry(frame: Frame) -> None:
    """DLC is 0-8 and bit 11 is zero: a 9-byte payload or an identifier beyond 11 bits is refused, never sent."""
    with pytest.raises(ValueError, match="expected"):
        encode_frame(frame)


def test_a_crc_over_the_data_alone_or_the_header_alone_is_a_crc_error() -> None:
    """The CRC covers header and data together: one computed over either part alone is a bad frame."""
    header, data = (3 << 12 | 0x123).to_bytes(2, "big"), b"\x01\x02\x03"
    for covered in (data, header):
        crc = binascii.crc_hqx(covered, 0xFFFF)
        assert crc != binascii.crc_hqx(header + data, 0xFFFF)
        d = FrameDecoder()
        assert d.feed(cobs.encode(header + data + crc.to_bytes(2, "big")) + b"\x00") == []
        assert (d.stats.bad_crc, d.stats.bad) == (1, 1)


def test_frames_carry_the_timestamp_of_the_read_that_completed_them() -> None:
    """The UART transport passes each read's time (the record command logs it): a frame split over two reads has the
    second's, and every frame one read completes has that read's."""
    a, b, c = Frame(0x021, b"\x01"), Frame(0x041, bytes(8)), Frame(0x051, b"")
    wire_b = encode_frame(b)
    d = FrameDecoder()
    first = d.feed(encode_frame(a) + wire_b[:5], timestamp=10.0)
    second = d.feed(wire_b[5:] + encode_frame(c), timestamp=11.5)
    assert first + second == [a, b, c]
    assert [f.timestamp for f in first + second] == [10.0, 11.5, 11.5]
