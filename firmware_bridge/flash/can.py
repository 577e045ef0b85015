"""CAN flashing through the ROM bootloader, AN3154, written here since no maintained library exists."""

from __future__ import annotations

import time

from firmware_bridge.flash import (
    BLOCK,
    FlashError,
    FlashResult,
    check_image,
    first_mismatch,
    pages_for,
    request_bootloader,
    verify_failed,
    wait_version,
)
from firmware_bridge.protocol import Frame
from firmware_bridge.transport import Transport, open_transport

ACK, NACK = 0x79, 0x1F
SYNC_ID, DATA_ID = 0x79, 0x04
GET, READ, GO, WRITE, ERASE = 0x00, 0x11, 0x21, 0x31, 0x43
REPLY_TIMEOUT = 1.0


class An3154Host:
    """The host side of AN3154 on one transport; every reply is matched on the command's identifier."""

    def __init__(self, transport: Transport, timeout: float = REPLY_TIMEOUT) -> None:
        self.t = transport
        self.timeout = timeout

    def _reply(self, ident: int, what: str) -> bytes:
        deadline = time.monotonic() + self.timeout
        while (left := deadline - time.monotonic()) > 0:
            f = self.t.recv(left)
            if f is not None and f.arbitration_id == ident:
                return f.data
        raise FlashError(
            f"no AN3154 reply to {what} within {self.timeout} s. Is the node in its ROM bootloader and alone in"
            " bootloader mode on the bus (at the bootloader's bit rate)? Power-cycle it and flash again"
        )

    def _ack(self, ident: int, what: str) -> None:
        data = self._reply(ident, what)
        if data[:1] != bytes([ACK]):
            raise FlashError(f"{what}: bootloader answered {'NACK' if data[:1] == bytes([NACK]) else data.hex()}")

    def sync(self) -> None:
        self.t.send(Frame(SYNC_ID, b""))
        self._ack(SYNC_ID, "sync (id 0x79)")

    def get(self) -> tuple[int, bytes]:
        self.t.send(Frame(GET, b""))
        self._ack(GET, "Get")
        n = self._reply(GET, "Get length")[0]
        version = self._reply(GET, "Get version")[0]
        commands = bytes(self._reply(GET, "Get command")[0] for _ in range(n))
        self._ack(GET, "Get end")
        return version, commands

    def erase(self, pages: tuple[int, ...]) -> None:
        for i in range(0, len(pages), 8):
            chunk = bytes(pages[i : i + 8])
            self.t.send(Frame(ERASE, chunk))
            self._ack(ERASE, f"Erase pages {list(chunk)}")
            self._ack(ERASE, f"Erase pages {list(chunk)} done")

    def write(self, address: int, block: bytes) -> None:
        self.t.send(Frame(WRITE, address.to_bytes(4, "big") + bytes([len(block) - 1])))
        self._ack(WRITE, f"Write 0x{address:08X}")
        for i in range(0, len(block), 8):
            self.t.send(Frame(DATA_ID, block[i : i + 8]))
            self._ack(WRITE, f"Write data 0x{address + i:08X}")
        self._ack(WRITE, f"Write 0x{address:08X} done")

    def read(self, address: int, n: int) -> bytes:
        self.t.send(Frame(READ, address.to_bytes(4, "big") + bytes([n - 1])))
        self._ack(READ, f"Read 0x{address:08X}")
        out = bytearray()
        while len(out) < n:
            out += self._reply(READ, f"Read data 0x{address + len(out):08X}")
        self._ack(READ, f"Read 0x{address:08X} done")
        return bytes(out[:n])

    def go(self, address: int) -> None:
        self.t.send(Frame(GO, address.to_bytes(4, "big")))
        self._ack(GO, f"Go 0x{address:08X}")


def flash_can(url: str, address: int, data: bytes, node: int, bootloader_url: str | None = None) -> FlashResult:
    """Enter the bootloader, erase, write in 256-byte blocks, read every block back, go, check the version.

    `bootloader_url` names the bus at the ROM bootloader's bit rate when it differs from the application's.
    """
    desc = check_image(address, data)
    pages = pages_for(address, len(data))
    if bootloader_url is not None:
        with open_transport(url) as app:
            request_bootloader(app, node)
        time.sleep(0.1)
        with open_transport(bootloader_url) as bus:
            _program(bus, address, data, pages)
        with open_transport(url) as app:
            version = wait_version(app, node, desc)
        return FlashResult(address, len(data), pages, version)
    with open_transport(url) as bus:
        request_bootloader(bus, node)
        time.sleep(0.1)
        _program(bus, address, data, pages)
        version = wait_version(bus, node, desc)
    return FlashResult(address, len(data), pages, version)


def _program(bus: Transport, address: int, data: bytes, pages: tuple[int, ...]) -> None:
    """AN3154 session: sync, Get, erase, write, verify every block by read-back, Go."""
    while bus.recv(0) is not None:
        pass
    host = An3154Host(bus)
    host.sync()
    host.get()
    host.erase(pages)
    blocks = [(address + i, data[i : i + BLOCK]) for i in range(0, len(data), BLOCK)]
    for a, block in blocks:
        host.write(a, block)
    for a, block in blocks:
        read = host.read(a, len(block))
        bad = first_mismatch(read, block)
        if bad is not None:
            raise verify_failed(a, bad, read, block)
    host.go(address)
