"""The wheel protocol: identifiers, cantools round trips, errors, and docs/protocol.md kept in step with the DBC."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_bridge import protocol
from firmware_bridge.protocol import (
    Frame,
    ProtocolError,
    decode,
    encode,
    frame_id,
    is_host_message,
    split_id,
    wrap_i16,
)
from firmware_bridge.protocol.docs import DOC_PATH, render
from firmware_bridge.protocol.params import PARAMS, param

REQUIRED = {
    "ESTOP", "CONTROL", "WHEEL_CMD", "ERROR", "STATUS", "WHEEL_TICKS", "WHEEL_VEL", "IMU",
    "HEARTBEAT", "FW_VERSION_REQ", "FW_VERSION", "PARAM_REQ", "PARAM_RESP", "ENTER_BOOTLOADER",
}  # fmt: skip


def test_message_set_complete_and_ids_fit_priority_then_node() -> None:
    db = protocol.database()
    assert {m.name for m in db.messages} == REQUIRED
    for m in db.messages:
        assert m.frame_id & 0xF == 0, f"{m.name}: base id must leave the node bits free"
        assert m.frame_id <= 0x7F0 and not m.is_extended_frame
        assert m.length <= 8
    assert frame_id("ESTOP", 0) == 0, "e-stop broadcast must be the highest-priority identifier"
    assert min(m.frame_id for m in db.messages) == frame_id("ESTOP", 0)
    # priority first: any node's command beats any node's status on arbitration
    assert frame_id("WHEEL_CMD", 15) < frame_id("STATUS", 1)
    assert split_id(frame_id("STATUS", 7)) == (4, 7)


def _signal_value(sig):
    """Any value a signal carries: a float32 for float signals, else a whole number of scale steps in range."""
    if sig.is_float:
        return st.floats(-1e6, 1e6, width=32)
    lo, hi = math.ceil(round(sig.minimum / sig.scale, 6)), math.floor(round(sig.maximum / sig.scale, 6))
    return st.integers(lo, hi).map(lambda k: k * sig.scale if sig.scale != 1 else k)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_every_message_round_trips_through_cantools(data) -> None:
    """Each signal its own drawn value, so swapped or dropped signals and sign errors cannot pass."""
    for m in protocol.database().messages:
        values = {s.name: data.draw(_signal_value(s), label=f"{m.name}.{s.name}") for s in m.signals}
        node = data.draw(st.integers(1, 15), label="node")
        f = encode(m.name, node, **values)
        assert len(f.data) == m.length
        d = decode(f)
        assert (d.name, d.node) == (m.name, node)
        for k, v in values.items():
            assert d.signals[k] == pytest.approx(v, rel=1e-6, abs=1e-9)


def test_wheel_cmd_extremes_and_scale() -> None:
    f = encode("WHEEL_CMD", 1, WheelFL=81.91, WheelFR=-81.92, WheelRL=0.01, WheelRR=-0.01, Seq=255)
    s = decode(f).signals
    assert (s["WheelFL"], s["WheelFR"], s["WheelRL"], s["WheelRR"], s["Seq"]) == pytest.approx(
        (81.91, -81.92, 0.01, -0.01, 255)
    )


def test_errors_name_what_was_wrong() -> None:
    with pytest.raises(ProtocolError, match="WHEEL_CMD"):
        encode("WHEEL_CMD", 1, WheelFL=100.0, WheelFR=0, WheelRL=0, WheelRR=0, Seq=0)
    for bad in (math.inf, -math.inf, math.nan):
        with pytest.raises(ProtocolError, match="WHEEL_CMD: cannot encode"):
            encode("WHEEL_CMD", 1, WheelFL=bad, WheelFR=0, WheelRL=0, WheelRR=0, Seq=0)
    with pytest.raises(ProtocolError, match="unknown message 'NOPE'"):
        encode("NOPE", 1)
    with pytest.raises(ProtocolError, match="node 16"):
        frame_id("STATUS", 16)
    with pytest.raises(ProtocolError, match="expected 8 data bytes, got 3"):
        decode(Frame(frame_id("STATUS", 1), b"\x00\x01\x02"))
    with pytest.raises(ProtocolError, match="no message with base 0x7f0"):
        decode(Frame(0x7F3, b""))
    with pytest.raises(ProtocolError, match="11-bit"):
        decode(Frame(0x800, b""))


def test_version_and_hash_come_from_the_dbc() -> None:
    assert (protocol.PROTO_MAJOR, protocol.PROTO_MINOR) == (1, 0)
    assert 0 <= protocol.PROTOCOL_HASH < 1 << 24
    import zlib

    assert protocol.PROTOCOL_HASH == zlib.crc32(protocol.canonical_table().encode()) & 0xFFFFFF
    assert "020 std WHEEL_CMD 8 HOST" in protocol.canonical_table()


def dbc_in_use(monkeypatch, old: str = "", new: str = ""):
    """The shipped DBC, with `old` replaced by `new` in its text, made the database the protocol module reads."""
    import cantools

    text = (Path(protocol.__file__).parent / "wheel.dbc").read_text()
    assert old in text
    edited = cantools.database.load_string(text.replace(old, new, 1), database_format="dbc")  # "" for "": as is
    monkeypatch.setattr(protocol, "database", lambda: edited)
    return edited


@pytest.mark.parametrize(
    ("old", "new"),
    [
        (
            'SG_ WheelFL : 0|14@1- (0.01,0) [-81.92|81.91] "rad/s"',
            'SG_ WheelFL : 0|14@1- (0.02,0) [-81.92|81.91] "rad/s"',
        ),
        ('SG_ WheelFL : 0|14@1- (0.01,0) [-81.92|81.91] "rad/s"', 'SG_ WheelFL : 0|14@1- (0.01,0) [-80|80] "rad/s"'),
        ('SG_ Seq : 56|8@1+ (1,0) [0|255] "" WHEEL', 'SG_ Seq : 56|8@1- (1,0) [0|255] "" WHEEL'),
        ('2 "ARM"', '2 "ENGAGE"'),
        ('SG_ Uptime : 32|32@1+ (1,0) [0|4294967295] "ms"', 'SG_ Uptime : 32|32@1+ (1,0) [0|4294967294] "ms"'),
        ('SG_ Uptime : 32|32@1+ (1,0) [0|4294967295] "ms"', 'SG_ Uptime : 32|32@1+ (1,0) [0|4294967295] "us"'),
        ("BO_ 64 STATUS: 8 WHEEL", "BO_ 64 STATUS: 8 HOST"),
    ],
)
def test_the_hash_covers_scale_range_signedness_byte_order_sender_unit_and_choices(monkeypatch, old, new) -> None:
    """A firmware built from a DBC that differs in any of these must not pass the handshake's hash check."""
    original = protocol.canonical_table()
    dbc_in_use(monkeypatch, old, new)
    assert protocol.canonical_table() != original


def test_the_hash_covers_byte_order_alone(monkeypatch) -> None:
    """The same bits read the other way round are another protocol: Uptime big-endian at the same start bit."""
    original = protocol.canonical_table()
    edited = dbc_in_use(monkeypatch)
    assert protocol.canonical_table() == original
    edited.get_message_by_name("STATUS").get_signal_by_name("Uptime").byte_order = "big_endian"
    assert protocol.canonical_table() != original


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("SG_ Uptime : 32|32@1+ (1,0) [0|4294967295]", "SG_ Uptime : 32|32@1+ (1.0,0.0) [0|4.294967295E+009]"),
        ('SG_ Reason : 0|8@1+ (1,0) [0|3] ""', 'SG_ Reason : 0|8@1+ (1.0,0) [0.0|3.0] ""'),
    ],
)
def test_the_hash_does_not_depend_on_how_a_number_is_spelled(monkeypatch, old, new) -> None:
    """A DBC re-saved by an editor that writes 1 as 1.0 or 1E+000 is the same protocol and must pass the handshake."""
    original = protocol.canonical_table()
    dbc_in_use(monkeypatch, old, new)
    assert protocol.canonical_table() == original


def test_the_hash_covers_an_ids_kind(monkeypatch) -> None:
    """WHEEL_CMD on a 29-bit id is another frame on the bus."""
    original = protocol.canonical_table()
    dbc_in_use(monkeypatch).get_message_by_name("WHEEL_CMD").is_extended_frame = True
    assert protocol.canonical_table() != original


def test_parameter_table_matches_dbc_choices() -> None:
    choices = protocol.message("PARAM_REQ").get_signal_by_name("ParamId").choices
    assert {str(v) for v in choices.values()} == {p.name for p in PARAMS}
    for p in PARAMS:
        assert p.minimum <= p.default <= p.maximum
    assert {p.name: p.default for p in PARAMS}["WATCHDOG_MS"] == 200.0


def test_protocol_md_is_generated_from_the_dbc() -> None:
    assert DOC_PATH.read_text() == render(), (
        "docs/protocol.md is stale: run python -m firmware_bridge.protocol.docs --write"
    )
    text = render()
    for m in protocol.database().messages:
        assert f"### {m.name} (0x{m.frame_id:03X}" in text
        for s in m.signals:
            assert f"| {s.name} | {s.start} | {s.length} |" in text
    assert f"0x{protocol.PROTOCOL_HASH:06X}" in text


def test_a_value_that_fits_the_bits_but_not_the_dbc_range_is_refused() -> None:
    """CONTROL.Action is 8 bits wide but its DBC range is [1|4]: 7 would go out as a byte the firmware refuses."""
    sig = protocol.message("CONTROL").get_signal_by_name("Action")
    assert (sig.length, sig.minimum, sig.maximum) == (8, 1, 4)
    for action in (0, 5, 7, 255):
        with pytest.raises(ProtocolError, match="CONTROL: cannot encode.*Action"):
            encode("CONTROL", 1, Action=action)
    assert [encode("CONTROL", 1, Action=a).data for a in (1, 4)] == [b"\x01", b"\x04"]


def _bit_limits(s) -> tuple[float, float]:
    """The physical values a signal's bits can carry, whatever its DBC range says."""
    lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
    return lo * s.scale + s.offset, hi * s.scale + s.offset


NARROWED = [
    (m.name, s.name)
    for m in protocol.database().messages
    for s in m.signals
    if not s.is_float and (s.minimum, s.maximum) != _bit_limits(s)
]


def test_the_dbc_has_ranges_narrower_than_their_bits() -> None:
    assert {("CONTROL", "Action"), ("ESTOP", "Reason"), ("STATUS", "State"), ("PARAM_REQ", "ParamId")} <= set(NARROWED)


@pytest.mark.parametrize(("name", "signal"), NARROWED)
def test_every_narrowed_range_is_enforced(name, signal) -> None:
    """One step beyond the DBC range, still inside the bit width, is refused naming the signal."""
    m = protocol.message(name)
    base = {s.name: s.minimum for s in m.signals}
    encode(name, 1, **base)  # the DBC minimum of every signal is accepted
    sig = m.get_signal_by_name(signal)
    bit_lo, bit_hi = _bit_limits(sig)
    outside = [v for v in (sig.minimum - sig.scale, sig.maximum + sig.scale) if bit_lo <= v <= bit_hi]
    assert outside
    for v in outside:
        with pytest.raises(ProtocolError, match=f"{name}: cannot encode.*{signal}"):
            encode(name, 1, **{**base, signal: v})


def _doc_rows(heading: str) -> list[list[str]]:
    """The body rows (stripped cells) of the first table after the docs/protocol.md line starting with `heading`."""
    lines = DOC_PATH.read_text().split(f"\n{heading}", 1)[1].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines[start + 2 : end]]  # past header, ---:


def test_host_messages_are_the_tables_host_rows_for_every_node() -> None:
    """Sender HOST in the identifier table, node 0-15 alike; WHEEL messages and unknown codes are not."""
    senders = {int(r[1], 16): r[4] for r in _doc_rows("## Identifiers")}
    assert len(senders) == 14 and set(senders.values()) == {"HOST", "WHEEL"}
    for code in range(0x80):
        for node in range(16):
            f = Frame(code << 4 | node, b"")
            assert is_host_message(f) == (senders.get(code << 4) == "HOST"), hex(f.arbitration_id)


@settings(max_examples=300, deadline=None)
@given(st.integers(-(1 << 40), 1 << 40))
@example(32767)
@example(32768)  # the edges of the 16-bit range, where a shifted wrap goes wrong
@example(-32768)
@example(-32769)
@example(65535)
def test_wrap_i16_is_the_twos_complement_of_the_low_16_bits(value: int) -> None:
    """What a free-running 16-bit encoder counter holds (protocol.md, Conventions), computed with int.from_bytes."""
    expected = int.from_bytes((value & 0xFFFF).to_bytes(2, "little"), "little", signed=True)
    assert wrap_i16(value) == expected
    f = encode("WHEEL_TICKS", 1, TicksFL=wrap_i16(value), TicksFR=0, TicksRL=0, TicksRR=0)
    assert f.data[:2] == (value & 0xFFFF).to_bytes(2, "little")


def test_every_parameter_takes_exactly_its_documented_range_by_id_and_by_name() -> None:
    """The Parameters table: Min and Max accepted, one float32 step beyond either or a non-finite value refused."""
    rows = _doc_rows("## Parameters")
    assert len(rows) == len(PARAMS)
    for pid, name, unit, default, lo, hi, _ in rows:
        spec = param(int(pid))
        assert spec is param(name) and (spec.id, spec.name, spec.unit) == (int(pid), name, unit)
        lo_f, hi_f = float(lo), float(hi)
        assert spec.accepts(lo_f) and spec.accepts(hi_f) and spec.accepts(float(default))
        below = float(np.nextafter(np.float32(lo_f), np.float32(-np.inf)))
        above = float(np.nextafter(np.float32(hi_f), np.float32(np.inf)))
        for refused in (below, above, math.inf, -math.inf, math.nan):
            assert not spec.accepts(refused), (name, refused)
    with pytest.raises(KeyError, match="unknown parameter 7"):
        param(7)


def _pack(signals: list[list[str]], values: dict[str, float], length: int) -> bytes:
    """Little-endian bit fields by protocol.md's Signal table: raw = value / scale, two's complement when signed."""
    word = 0
    for name, start, bits, kind, scale, *_ in signals:
        if kind == "float32":
            raw = int.from_bytes(struct.pack("<f", values[name]), "little")
        else:
            raw = round(values[name] / float(scale)) & ((1 << int(bits)) - 1)
        word |= raw << int(start)
    return word.to_bytes(length, "little")


def test_the_documented_examples_are_the_signal_tables_bit_layout() -> None:
    """Each "Example, node 1" of protocol.md, packed by hand from its message's Signal table, is encode()'s frame."""
    sections = DOC_PATH.read_text().split("\n### ")[1:]
    example = r"(\w+) \(0x(\w+) (?s:.*)\nExample, node 1: (.*) -> id 0x(\w+), data `(.*)`"
    examples = [m.groups() for m in map(re.compile(example).match, sections) if m]
    assert {e[0] for e in examples} == {"WHEEL_CMD", "STATUS", "FW_VERSION", "PARAM_REQ"}
    for name, base, assigned, ident, data in examples:
        values = {k: float(v) for k, v in (a.split("=") for a in assigned.split(", "))}
        expected = bytes.fromhex(data)
        assert _pack(_doc_rows(f"### {name} ("), values, len(expected)) == expected, name
        f = encode(name, 1, **{k: int(v) if v.is_integer() else v for k, v in values.items()})
        assert f == Frame(int(base, 16) | 1, expected) and f.arbitration_id == int(ident, 16), name


def test_lookups_of_unknown_names_list_the_known_ones() -> None:
    """An unknown message or choice name is refused naming it and listing what the DBC has."""
    names = [m.name for m in protocol.database().messages]
    with pytest.raises(ProtocolError, match="unknown message 'STAT'; expected one of ") as exc:
        protocol.message("STAT")
    assert all(n in str(exc.value) for n in names)
    with pytest.raises(ProtocolError, match="STATUS.State: no choice 'RUNNING'; expected one of") as exc:
        protocol.choice("STATUS", "State", "RUNNING")
    assert all(s in str(exc.value) for s in ("BOOT", "IDLE", "ARMED", "FAULT", "ESTOP"))  # the state machine's states
    assert protocol.choice("STATUS", "State", "ESTOP") == 4


def test_a_value_without_a_name_is_labelled_with_its_number() -> None:
    """protocol.md: ERROR Code 6 is reserved (no name) and Faults is a bit field without a table."""
    assert protocol.label("ERROR", "Code", 4) == "STALE_SEQ"
    assert protocol.label("ERROR", "Code", 6) == "6"
    assert protocol.label("STATUS", "Faults", 5) == "5"


def test_a_negative_identifier_is_refused_as_not_11_bit() -> None:
    with pytest.raises(ProtocolError, match="expected an 11-bit identifier"):
        decode(Frame(-1, b""))
    with pytest.raises(ProtocolError, match="expected an 11-bit identifier"):
        decode(Frame(0x040 - 0x800, bytes(8)))  # STATUS's code, one 11-bit range below


def _reversed_dbc(text: str) -> str:
    """The DBC with its messages, each message's signals and each value table written in the opposite order."""
    head, rest = text.split("\nBO_ ", 1)
    blocks, tail = ("BO_ " + rest).split("\n\n\nCM_ ", 1)
    messages = [b.splitlines() for b in blocks.split("\n\n")]
    blocks = "\n\n".join("\n".join([m[0], *reversed(m[1:])]) for m in reversed(messages))

    def reverse_table(match: re.Match) -> str:
        pairs = re.findall(r'\d+ "[^"]*"', match.group(2))
        return f"{match.group(1)} {' '.join(reversed(pairs))} ;"

    tail = re.sub(r"^(VAL_ \d+ \w+) (.*) ;$", reverse_table, tail, flags=re.M)
    return f"{head}\n{blocks}\n\n\nCM_ {tail}"


def test_the_hash_does_not_depend_on_the_order_the_dbc_lists_things_in(monkeypatch) -> None:
    """A DBC editor may write messages and named values in another order: the same protocol, the same hash (signals
    cantools sorts by start bit itself)."""
    import cantools

    original = protocol.canonical_table()
    text = (Path(protocol.__file__).parent / "wheel.dbc").read_text()
    edited = cantools.database.load_string(_reversed_dbc(text), database_format="dbc")
    shipped = protocol.database()
    assert [m.name for m in edited.messages] == [m.name for m in reversed(shipped.messages)]
    status = edited.get_message_by_name("STATUS")
    assert list(status.get_signal_by_name("State").choices) == [4, 3, 2, 1, 0]
    monkeypatch.setattr(protocol, "database", lambda: edited)
    assert protocol.canonical_table() == original


def test_the_docs_command_prints_the_document_and_writes_it_only_when_asked(tmp_path, monkeypatch, capsys) -> None:
    """`python -m firmware_bridge.protocol.docs` prints docs/protocol.md; `--write` writes it and prints nothing."""
    from firmware_bridge.protocol import docs

    shipped = DOC_PATH.read_text()
    target = tmp_path / "protocol.md"
    monkeypatch.setattr(docs, "DOC_PATH", target)
    assert docs.main([]) == 0
    assert capsys.readouterr().out == shipped and not target.exists()
    assert docs.main(["--write"]) == 0
    assert target.read_text() == shipped and capsys.readouterr().out == ""
