"""UART framing: COBS + CRC16, maximum length, resynchronisation, bad frames counted; hypothesis fuzzing."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.framing import MAX_ENCODED, FrameDecoder, crc16, encode_frame
from firmware_bridge.protocol import Frame

frames = st.builds(Frame, st.integers(0, 0x7FF), st.binary(max_size=8))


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
@given(st.lists(st.one_of(frames.map(encode_frame), st.binary(max_size=20)), max_size=8))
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
