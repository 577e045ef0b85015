"""UART framing: DLC and CAN identifier, payload, a CRC16-CCITT, COBS-encoded and ended by 0x00."""

from __future__ import annotations

import binascii
from dataclasses import dataclass

from cobs import cobs

from firmware_bridge.protocol import MAX_ID, Frame

DELIMITER = b"\x00"
CRC_INIT = 0xFFFF
MAX_PAYLOAD = 8
MAX_RAW = 2 + MAX_PAYLOAD + 2
# COBS adds one byte per 254, so one for a frame this short; the decoder drops a longer run before decoding it, so
# no frame it decodes is longer than MAX_RAW
MAX_ENCODED = MAX_RAW + 1


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: polynomial 0x1021, init 0xFFFF, no reflection, no final xor."""
    return binascii.crc_hqx(data, CRC_INIT)


def header(arbitration_id: int, dlc: int) -> bytes:
    """Two bytes, big-endian: DLC in bits 15-12, bit 11 zero, the 11-bit identifier in bits 10-0."""
    return (dlc << 12 | arbitration_id).to_bytes(2, "big")


def encode_frame(frame: Frame) -> bytes:
    """Header (DLC + identifier), data, CRC16 over both (big-endian), COBS, then the delimiter."""
    if not 0 <= frame.arbitration_id <= MAX_ID:
        raise ValueError(f"identifier 0x{frame.arbitration_id:x}: expected 0..0x7ff")
    if len(frame.data) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(frame.data)} bytes: expected at most {MAX_PAYLOAD}")
    raw = header(frame.arbitration_id, len(frame.data)) + frame.data
    return cobs.encode(raw + crc16(raw).to_bytes(2, "big")) + DELIMITER


@dataclass
class FrameStats:
    """Counters of the decoder: good frames and each kind of rejected one."""

    frames: int = 0
    bad_crc: int = 0
    bad_cobs: int = 0
    too_long: int = 0
    too_short: int = 0
    bad_header: int = 0

    @property
    def bad(self) -> int:
        return self.bad_crc + self.bad_cobs + self.too_long + self.too_short + self.bad_header


class FrameDecoder:
    """Byte stream -> frames. A bad frame is counted and dropped; decoding restarts at the next delimiter."""

    def __init__(self) -> None:
        self.stats = FrameStats()
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes, timestamp: float = 0.0) -> list[Frame]:
        """Consume bytes, return the complete good frames in order."""
        out: list[Frame] = []
        chunks = bytes(data).split(DELIMITER)
        for i, chunk in enumerate(chunks):
            if not self._overflow:
                self._buf += chunk
                if len(self._buf) > MAX_ENCODED:
                    self._overflow = True
                    self._buf.clear()
            if i == len(chunks) - 1:
                break
            if self._overflow:
                self.stats.too_long += 1
                self._overflow = False
            elif self._buf:
                frame = self._parse(bytes(self._buf), timestamp)
                if frame is not None:
                    out.append(frame)
            self._buf.clear()
        return out

    def _parse(self, encoded: bytes, timestamp: float) -> Frame | None:
        try:
            raw = cobs.decode(encoded)
        except cobs.DecodeError:
            self.stats.bad_cobs += 1
            return None
        if len(raw) < 4:
            self.stats.too_short += 1
            return None
        body, crc = raw[:-2], int.from_bytes(raw[-2:], "big")
        if crc16(body) != crc:
            self.stats.bad_crc += 1
            return None
        word = int.from_bytes(body[:2], "big")
        if word & 0x0800 or word >> 12 != len(body) - 2:  # a truncated frame never matches its DLC
            self.stats.bad_header += 1
            return None
        ident = word & MAX_ID
        self.stats.frames += 1
        return Frame(ident, body[2:], timestamp)
