"""Flashing through the STM32 ROM bootloader: erase, write, verify by read-back, go, then check the version."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from stm32loader.bootloader import CHIP_IDS

from firmware_bridge.image import (
    FLASH_BASE,
    MAX_IMAGE,
    MAX_PAGES,
    SUPPORTED_PARTS,
    Descriptor,
    ImageError,
    Part,
    read_descriptor,
)
from firmware_bridge.protocol import PROTO_MAJOR, PROTOCOL_HASH, Frame, ProtocolError, decode, encode
from firmware_bridge.protocol.params import BOOTLOADER_MAGIC
from firmware_bridge.transport import Transport

BLOCK = 256
T = TypeVar("T")


class FlashError(RuntimeError):
    """Flashing failed; the message says what happened and what to do next."""


@dataclass(frozen=True, slots=True)
class FlashResult:
    address: int
    size: int
    pages: tuple[int, ...]
    version: dict


def check_image(address: int, data: bytes) -> Descriptor:
    """Refuse, before anything is sent, an image that would not boot where it goes or fit the erase
    commands, or that the host could not talk to after flashing (no descriptor, another protocol)."""
    if address != FLASH_BASE:
        raise ImageError(
            f"image starts at 0x{address:08X}; expected 0x{FLASH_BASE:08X}, the start of flash, where the vector "
            "table and the descriptor (offset 0x200) must sit (a .hex without its type-04 address record starts at 0)"
        )
    if len(data) > MAX_IMAGE:
        raise ImageError(
            f"image of {len(data)} bytes; expected at most {MAX_IMAGE} ({MAX_PAGES} pages of {MAX_IMAGE // MAX_PAGES}"
            " bytes, the most the bootloader's erase command can name on any part this host flashes)"
        )
    desc = read_descriptor(data)
    if desc is None:
        raise ImageError(
            f"image at 0x{address:08X} ({len(data)} bytes) has no valid CSMC descriptor at offset 0x200;"
            " expected firmware built for this protocol (see docs/protocol.md, Flashing)"
        )
    if desc.proto_major != PROTO_MAJOR:
        raise ImageError(
            f"image speaks protocol {desc.proto_major}.{desc.proto_minor}, this host major version {PROTO_MAJOR};"
            " build the firmware for this protocol or update the host"
        )
    if desc.proto_hash != PROTOCOL_HASH:
        raise ImageError(
            f"image speaks protocol hash 0x{desc.proto_hash:06X}, this host 0x{PROTOCOL_HASH:06X};"
            " build the firmware from this wheel.dbc or update the host"
        )
    return desc


def untouched(found: str | None) -> str:
    """What a refusal before any erase leaves; `found`: what the host saw of a node that may have no firmware at all."""
    if found:
        return (
            f"Nothing was erased: the node's flash is as it was, but {found}, so it may be blank (or left in its"
            " bootloader by a failed flash) and have no firmware to run"
        )
    return "Nothing was erased: reset the robot (or power it off and on) and it runs the firmware it had"


def check_part(product_id: int, size: int, interface: str, found: str | None = None) -> Part:
    """The part to erase by page number, or a refusal before the first erase: elsewhere those numbers erase other
    regions, an image its erase cannot name would be erased only in part, and a part whose ROM bootloader lacks the
    `interface` ("CAN", "USART") answering there is not the ROM bootloader SUPPORTED_PARTS describes."""
    part, kept = SUPPORTED_PARTS.get(product_id), untouched(found)
    if part is None:
        known = CHIP_IDS.get(product_id)
        what = f"{known} in stm32loader's list" if known else "a part stm32loader does not list"
        supported = ", ".join(f"0x{pid:03X} {known_part}" for pid, known_part in SUPPORTED_PARTS.items())
        raise FlashError(
            f"refusing to flash: the bootloader reports product ID 0x{product_id:03X} ({what}); expected one of"
            f" {supported}. The erase commands number flash pages, and on another part the same numbers name other"
            f" regions (16-128 KiB sectors on an F4), so erasing could destroy flash beyond the image. {kept}."
            " Check that this is the robot you meant to flash; a board with another MCU needs a flasher that knows"
            " its flash layout (STM32CubeProgrammer)"
        )
    if interface not in part.bootloader:
        speaks = ", ".join(f"0x{pid:03X} {p}" for pid, p in SUPPORTED_PARTS.items() if interface in p.bootloader)
        raise FlashError(
            f"refusing to flash: the bootloader reports product ID 0x{product_id:03X} ({part}), whose ROM bootloader"
            f" listens on {part.bootloader} (AN2606), not {interface}; expected a part whose ROM bootloader speaks"
            f" {interface} ({speaks}). Whatever answered is not the bootloader this host knows. {kept}"
        )
    if size > part.max_image:
        raise FlashError(
            f"refusing to flash: the image of {size} bytes is larger than the {part.max_image} bytes ({MAX_PAGES} pages"
            f" of {part.page_size}) the erase command can name on this part, 0x{product_id:03X} {part.name}; expected"
            f" firmware built for this board. {kept}"
        )
    return part


def pages_for(address: int, size: int, page_size: int, base: int = FLASH_BASE) -> tuple[int, ...]:
    first = (address - base) // page_size
    last = (address - base + size - 1) // page_size
    return tuple(range(first, last + 1))


def erase_chunks(pages: tuple[int, ...], chunk: int) -> list[tuple[int, ...]]:
    """The erase commands, `chunk` pages each, the image's last pages first: a device whose flash ends before the
    image does refuses the first command, before any page is erased, and keeps the firmware it runs."""
    return [pages[max(0, i - chunk) : i] for i in range(len(pages), 0, -chunk)]


def erase_refused(pages: tuple[int, ...], of: int, first: bool, why: str, found: str | None = None) -> FlashError:
    """What an erase the bootloader refused means: with the first command (the image's last pages), the image
    reaches beyond the device's flash and nothing was erased; later, the device keeps only part of its firmware."""
    if first:
        return FlashError(
            f"the bootloader refused to erase pages {pages[0]}-{pages[-1]}, the last of the image's {of} ({why}):"
            f" the image reaches beyond this device's flash, so expected firmware built for this board."
            f" {untouched(found)}"
        )
    return FlashError(
        f"the bootloader refused to erase pages {pages[0]}-{pages[-1]} ({why}), after the image's later pages were"
        " erased: the robot has no whole firmware now and stays in its ROM bootloader; flash a good image with"
        " --in-bootloader"
    )


def first_mismatch(read: bytes, expected: bytes) -> int | None:
    if len(read) != len(expected):
        return min(len(read), len(expected))
    for i, (a, b) in enumerate(zip(read, expected, strict=True)):
        if a != b:
            return i
    return None


def verify_failed(address: int, offset: int, read: bytes, expected: bytes) -> FlashError:
    got = f"0x{read[offset]:02X}" if offset < len(read) else "nothing"
    return FlashError(
        f"verify failed at 0x{address + offset:08X}: read {got}, expected 0x{expected[offset]:02X}."
        " The flash was not written correctly; the robot must not be driven. On CAN, first make sure no other"
        " node or host program was on the bus (their frames share the bootloader's ids and corrupt the"
        " transfer): power them off or use --bootloader-bus. Run the flash again; if it fails at the same"
        " address the part may be write-protected (clear it with a write-unprotect) or worn."
    )


def first_heard(transport: Transport, within: float, accept: Callable[[Frame], T | None]) -> T | None:
    """What `accept` makes of the first frame it accepts (anything but None) within `within` s; else None."""
    deadline = time.monotonic() + within
    while (left := deadline - time.monotonic()) > 0:
        frame = transport.recv(left)
        if frame is not None and (got := accept(frame)) is not None:
            return got
    return None


def request_bootloader(transport: Transport, node: int) -> None:
    """Ask the application to reset into the ROM bootloader; only one heard is asked, so a wrong node number strands
    nothing and a bootloader already waiting hears its sync first."""
    transport.send(encode("ENTER_BOOTLOADER", node, Magic=BOOTLOADER_MAGIC))


def wait_version(transport: Transport, node: int, desc: Descriptor, timeout: float = 3.0) -> dict:
    """After Go: poll FW_VERSION until the application reports the image's version, or fail clearly."""
    deadline = time.monotonic() + timeout
    next_req = 0.0
    last = None
    while time.monotonic() < deadline:
        if time.monotonic() >= next_req:
            transport.send(encode("FW_VERSION_REQ", node))
            next_req = time.monotonic() + 0.2
        frame = transport.recv(0.05)
        if frame is None:
            continue
        try:
            d = decode(frame)
        except ProtocolError:
            continue
        if d.name == "FW_VERSION" and d.node == node:
            last = d.signals
            got = (last["FwMajor"], last["FwMinor"], last["FwPatch"])
            if got == desc.fw_version and last["ProtoHash"] == desc.proto_hash:
                return dict(last)
    if last is None:
        raise FlashError(
            f"node {node} sent no FW_VERSION within {timeout:.0f} s after Go; the image may not start."
            " Power-cycle the robot and run `fwbridge info`; flash again if it stays silent"
        )
    raise FlashError(
        f"node {node} reports firmware {last['FwMajor']}.{last['FwMinor']}.{last['FwPatch']} (protocol hash"
        f" 0x{last['ProtoHash']:06X}), expected {'.'.join(map(str, desc.fw_version))} (0x{desc.proto_hash:06X}); the"
        " old image is still running. Check the node number and flash again"
    )
