"""The wheel protocol: identifiers, cantools round trips, errors, and docs/protocol.md kept in step with the DBC."""

from __future__ import annotations

import math

import pytest

from firmware_bridge import protocol
from firmware_bridge.protocol import Frame, ProtocolError, decode, encode, frame_id, split_id
from firmware_bridge.protocol.docs import DOC_PATH, render
from firmware_bridge.protocol.params import PARAMS

REQUIRED = {
    "ESTOP", "CONTROL", "WHEEL_CMD", "ERROR", "STATUS", "WHEEL_TICKS", "WHEEL_VEL", "IMU",
    "HEARTBEAT", "FW_VERSION_REQ", "FW_VERSION", "PARAM_REQ", "PARAM_RESP", "ENTER_BOOTLOADER",
}  # fmt: skip


def _mid(sig) -> float | int:
    v = (sig.minimum + sig.maximum) / 2 if sig.is_float else round(((sig.minimum + sig.maximum) / 2) / sig.scale)
    return v if sig.is_float else v * sig.scale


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


def test_every_message_round_trips_through_cantools() -> None:
    for m in protocol.database().messages:
        values = {s.name: _mid(s) for s in m.signals}
        f = encode(m.name, 5, **values)
        assert len(f.data) == m.length
        d = decode(f)
        assert (d.name, d.node) == (m.name, 5)
        for k, v in values.items():
            assert d.signals[k] == pytest.approx(v, abs=1e-6)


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
    assert "020 WHEEL_CMD 8" in protocol.canonical_table()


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
