"""Firmware images: the descriptor block the host and the emulator read, the flash pages of the parts they go to,
and a builder for test images."""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from firmware_bridge.protocol import PROTO_MAJOR, PROTO_MINOR, PROTOCOL_HASH

FLASH_BASE = 0x08000000
DESCRIPTOR_OFFSET = 0x200
DESCRIPTOR_MAGIC = b"CSMC"
DESCRIPTOR_SIZE = 16
MAX_PAGES = 256  # the erase commands name a page by one byte


@dataclass(frozen=True, slots=True)
class Part:
    """A part the host flashes: its erase commands number pages of `page_size` bytes from FLASH_BASE."""

    name: str
    page_size: int
    bootloader: str  # the interfaces its ROM bootloader listens on (AN2606)

    @property
    def max_image(self) -> int:
        """The most bytes from FLASH_BASE the erase command's one-byte page numbers can name on this part."""
        return MAX_PAGES * self.page_size

    def __str__(self) -> str:
        return f"{self.name} ({self.page_size // 1024} KiB pages)"


SUPPORTED_PARTS = {
    0x410: Part("STM32F1 medium density", 1024, "USART1"),
    0x412: Part("STM32F1 low density", 1024, "USART1"),
    0x414: Part("STM32F1 high density", 2048, "USART1"),
    0x418: Part("STM32F105/107 connectivity line", 2048, "USART1, USART2 remapped, CAN2 remapped, USB DFU"),
}
"""The product IDs (Get ID) whose flash layout the host knows, one table for host and emulator: page sizes from
AN2606's device table (stm32flash's dev_table.c) and OpenOCD's stm32f1x.c, interfaces from AN2606's table of embedded
bootloaders; each erases with Erase 0x43 (one-byte page numbers; USART protocol V2.2, CAN V2.0). Left out: 0x430, XL
density (2 KiB pages, 1 MiB in two banks), whose bootloader (USART V3.0, no CAN) has only Extended Erase 0x44 (two-byte
page numbers), which stm32loader would send but the emulator does not model, so no test has seen this host erase one."""

MAX_IMAGE = max(part.max_image for part in SUPPORTED_PARTS.values())
"""The largest image before the part is known (Get ID): what the erase command names on the part of largest pages."""


class ImageError(ValueError):
    """A firmware file that cannot be flashed; the message says what was expected."""


@dataclass(frozen=True, slots=True)
class Descriptor:
    """What a firmware image says about itself."""

    proto_major: int
    proto_minor: int
    fw_version: tuple[int, int, int]
    proto_hash: int

    def pack(self) -> bytes:
        body = DESCRIPTOR_MAGIC + bytes([self.proto_major, self.proto_minor, *self.fw_version])
        body += self.proto_hash.to_bytes(3, "little")
        return body + struct.pack("<I", zlib.crc32(body))


def read_descriptor(image: bytes) -> Descriptor | None:
    """The descriptor at DESCRIPTOR_OFFSET, or None when the image has none (or a corrupt one)."""
    block = image[DESCRIPTOR_OFFSET : DESCRIPTOR_OFFSET + DESCRIPTOR_SIZE]
    if len(block) < DESCRIPTOR_SIZE or block[:4] != DESCRIPTOR_MAGIC:
        return None
    if zlib.crc32(block[:12]) != struct.unpack("<I", block[12:16])[0]:
        return None
    return Descriptor(block[4], block[5], (block[6], block[7], block[8]), int.from_bytes(block[9:12], "little"))


def build_image(fw_version: tuple[int, int, int], size: int = 4096, proto_hash: int = PROTOCOL_HASH) -> bytes:
    """A test image: a vector table stub, the descriptor, and a deterministic body of `size` bytes."""
    if size < DESCRIPTOR_OFFSET + DESCRIPTOR_SIZE:
        raise ImageError(f"size {size}: expected at least {DESCRIPTOR_OFFSET + DESCRIPTOR_SIZE} bytes")
    body = bytearray((i * 7 + 3) & 0xFF for i in range(size))
    body[0:8] = struct.pack("<II", 0x20005000, FLASH_BASE + DESCRIPTOR_OFFSET + DESCRIPTOR_SIZE + 1)
    desc = Descriptor(PROTO_MAJOR, PROTO_MINOR, fw_version, proto_hash)
    body[DESCRIPTOR_OFFSET : DESCRIPTOR_OFFSET + DESCRIPTOR_SIZE] = desc.pack()
    return bytes(body)


def load_image(path: Path) -> tuple[int, bytes]:
    """(start address, bytes) of a .bin (at FLASH_BASE) or an Intel .hex file."""
    if path.is_dir():
        raise ImageError(f"{path}: is a directory; expected a .bin or .hex firmware file")
    if not path.is_file():
        raise ImageError(f"{path}: no such firmware file; expected a .bin or .hex image")
    if path.suffix.lower() == ".hex":
        return _load_hex(path)
    if path.suffix.lower() != ".bin":
        raise ImageError(f"{path}: expected a .bin or .hex firmware file, got {path.suffix or 'no suffix'}")
    data = _read(path)
    if not data:
        raise ImageError(
            f"{path}: the firmware file is empty (0 bytes); expected a .bin image starting at 0x{FLASH_BASE:08X}"
        )
    return FLASH_BASE, data


def _read(path: Path) -> bytes:
    """The file's bytes; one the user may not read is bad input (exit 2), where a failing disk (EIO) stays a failure."""
    try:
        return path.read_bytes()
    except PermissionError as exc:
        raise ImageError(
            f"{path}: cannot read the firmware file ({exc.strerror or exc}); expected a readable .bin or .hex image"
        ) from None


def _load_hex(path: Path) -> tuple[int, bytes]:
    raw = _read(path)
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ImageError(
            f"{path}:{line}: byte 0x{raw[exc.start]:02X} is not ASCII; expected an Intel HEX text file"
        ) from None
    mem: dict[int, int] = {}
    upper = 0
    ended = False
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        if not line.startswith(":"):
            raise ImageError(f"{path}:{n}: expected an Intel HEX record starting with ':'")
        try:
            rec = bytes.fromhex(line[1:])
        except ValueError:
            raise ImageError(f"{path}:{n}: expected hexadecimal digits") from None
        if len(rec) < 5 or len(rec) != rec[0] + 5 or sum(rec) & 0xFF:
            raise ImageError(
                f"{path}:{n}: bad record length or checksum; expected ':' + byte count + 2 address bytes + type +"
                " that many data bytes + a checksum that makes all bytes sum to 0 mod 256"
            )
        count, addr, kind, payload = rec[0], int.from_bytes(rec[1:3], "big"), rec[3], rec[4 : 4 + rec[0]]
        if kind == 0:
            for i in range(count):
                mem[upper + addr + i] = payload[i]
        elif kind == 1:
            ended = True
            break
        elif kind == 4:
            upper = int.from_bytes(payload, "big") << 16
        elif kind == 2:
            upper = int.from_bytes(payload, "big") << 4
    if not mem:
        raise ImageError(f"{path}: no data records (type 00); expected an Intel HEX image with the firmware's bytes")
    if not ended:
        raise ImageError(
            f"{path}: no end-of-file record (type 01, ':00000001FF'); the file may be cut short. Expected an"
            " Intel HEX file ending in its EOF record, as every linker writes it"
        )
    start, end = min(mem), max(mem) + 1
    if end - start > MAX_IMAGE:  # checked before the gaps are filled: a sparse file spans gigabytes
        raise ImageError(
            f"{path}: data records span 0x{start:08X}..0x{end - 1:08X} ({end - start} bytes); expected one image"
            f" of at most {MAX_IMAGE} bytes ({MAX_PAGES} pages of {MAX_IMAGE // MAX_PAGES}) from 0x{FLASH_BASE:08X}"
        )
    return start, bytes(mem.get(a, 0xFF) for a in range(start, end))
