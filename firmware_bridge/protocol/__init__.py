"""The wheel protocol defined once in wheel.dbc: identifiers, encode/decode through cantools, version and hash."""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from typing import Any

import cantools
from cantools.database.can import Database, Message

NODE_BITS = 4
NODE_MASK = (1 << NODE_BITS) - 1
BROADCAST = 0
NODES = range(1, 16)
MAX_ID = 0x7FF


class ProtocolError(ValueError):
    """A frame or a request that the wheel protocol does not allow."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One CAN-style frame: 11-bit identifier and up to 8 data bytes (the same on CAN and UART)."""

    arbitration_id: int
    data: bytes
    timestamp: float = field(default=0.0, compare=False)


@dataclass(frozen=True, slots=True)
class Decoded:
    """A decoded frame: message name, node (0 = broadcast) and raw-scaled signal values (choices not applied)."""

    name: str
    node: int
    signals: dict[str, Any]


@lru_cache(maxsize=1)
def database() -> Database:
    """The message database, loaded once from the packaged wheel.dbc."""
    text = (resources.files("firmware_bridge.protocol") / "wheel.dbc").read_text()
    return cantools.database.load_string(text, database_format="dbc")


@lru_cache(maxsize=1)
def host_messages() -> frozenset[int]:
    """Base ids (node 0) of the messages the host sends (WHEEL_CMD, CONTROL, ESTOP, ...), by the DBC's senders."""
    return frozenset(m.frame_id for m in database().messages if m.senders == ["HOST"])


def is_host_message(frame: Frame) -> bool:
    """Whether a frame carries one of the host's messages, whichever node it addresses."""
    return frame.arbitration_id & ~NODE_MASK in host_messages()


def _version() -> tuple[int, int]:
    m = re.fullmatch(r"csmc-wheel (\d+)\.(\d+)", database().version or "")
    if m is None:
        raise ProtocolError(f'wheel.dbc: expected VERSION "csmc-wheel MAJOR.MINOR", got {database().version!r}')
    return int(m.group(1)), int(m.group(2))


PROTO_MAJOR, PROTO_MINOR = _version()


def message(name: str) -> Message:
    """The DBC message of that name; ProtocolError lists the names when it is unknown."""
    try:
        return database().get_message_by_name(name)
    except KeyError:
        names = ", ".join(m.name for m in database().messages)
        raise ProtocolError(f"unknown message {name!r}; expected one of {names}") from None


def frame_id(name: str, node: int) -> int:
    """11-bit identifier: message priority code in the high 7 bits, node (0 = broadcast, 1-15) in the low 4."""
    if not 0 <= node <= NODE_MASK:
        raise ProtocolError(f"node {node}: expected 0 (broadcast) or 1-15")
    return message(name).frame_id | node


def wrap_i16(value: int) -> int:
    """A value as a free-running signed 16-bit counter holds it (encoder counts, and their differences)."""
    return ((value + 0x8000) & 0xFFFF) - 0x8000


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(priority code, node) of an identifier."""
    return arbitration_id >> NODE_BITS, arbitration_id & NODE_MASK


def encode(name: str, node: int, *, strict: bool = True, **signals: Any) -> Frame:
    """Encode one message for a node; values outside the DBC ranges are a ProtocolError naming the signal.

    strict=False skips the range checks (half the cost) for a sender whose values are in range by construction.
    """
    msg = message(name)
    try:
        data = msg.encode(signals, scaling=True, strict=strict) if msg.signals else b""
    except (cantools.database.EncodeError, KeyError, TypeError, ValueError, OverflowError) as exc:
        raise ProtocolError(f"{name}: cannot encode {signals}: {exc}") from None
    return Frame(frame_id(name, node), bytes(data))


def decode(frame: Frame) -> Decoded:
    """Decode one frame; an unknown identifier or a wrong length is a ProtocolError, never a guess."""
    if not 0 <= frame.arbitration_id <= MAX_ID:
        raise ProtocolError(f"identifier 0x{frame.arbitration_id:x}: expected an 11-bit identifier")
    base = frame.arbitration_id & ~NODE_MASK
    try:
        msg = database().get_message_by_frame_id(base)
    except KeyError:
        raise ProtocolError(f"identifier 0x{frame.arbitration_id:03x}: no message with base 0x{base:03x}") from None
    if len(frame.data) != msg.length:
        raise ProtocolError(f"{msg.name}: expected {msg.length} data bytes, got {len(frame.data)}")
    signals = msg.decode(frame.data, decode_choices=False, scaling=True) if msg.signals else {}
    return Decoded(msg.name, frame.arbitration_id & NODE_MASK, dict(signals))


def choice(message_name: str, signal: str, label: str) -> int:
    """The numeric value of a named choice (VAL_ table), e.g. choice("STATUS", "State", "ARMED")."""
    sig = message(message_name).get_signal_by_name(signal)
    for value, name in (sig.choices or {}).items():
        if str(name) == label:
            return int(value)
    raise ProtocolError(
        f"{message_name}.{signal}: no choice {label!r}; expected one of {list((sig.choices or {}).values())}"
    )


def label(message_name: str, signal: str, value: int) -> str:
    """The choice name of a value, or the number itself when the table has none."""
    choices = message(message_name).get_signal_by_name(signal).choices or {}
    return str(choices.get(int(value), value))


def _exact(x: float | None) -> str:
    """A DBC number as its value, not its spelling: 1, 1.0 and 1E+000 are one number, written exactly (repr)."""
    return "-" if x is None else repr(float(x))


def canonical_table() -> str:
    """What the protocol hash covers: ids and their kind, lengths, senders, signal layouts, numbers, units, choices."""
    lines = []
    for msg in sorted(database().messages, key=lambda m: m.frame_id):
        ext = "ext" if msg.is_extended_frame else "std"
        lines.append(f"{msg.frame_id:03x} {ext} {msg.name} {msg.length} {','.join(msg.senders)}")
        for s in sorted(msg.signals, key=lambda s: s.start):
            kind = "f" if s.is_float else ("s" if s.is_signed else "u")
            order = "le" if s.byte_order == "little_endian" else "be"
            numbers = " ".join(_exact(x) for x in (s.scale, s.offset, s.minimum, s.maximum))
            lines.append(f" {s.name} {s.start} {s.length} {order} {kind} {numbers} {s.unit or '-'}")
            for value, name in sorted((s.choices or {}).items()):
                lines.append(f"  {value} {name}")
    return "\n".join(lines) + "\n"


PROTOCOL_HASH = zlib.crc32(canonical_table().encode()) & 0xFFFFFF
