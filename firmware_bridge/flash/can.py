"""CAN flashing through the ROM bootloader, AN3154, written here since no maintained library exists."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import wraps
from typing import ParamSpec, TypeVar

from csmc.termination import interrupts_held
from firmware_bridge.flash import (
    BLOCK,
    FlashError,
    FlashResult,
    check_image,
    check_part,
    erase_chunks,
    erase_refused,
    first_heard,
    first_mismatch,
    pages_for,
    request_bootloader,
    verify_failed,
    wait_version,
)
from firmware_bridge.protocol import Frame, ProtocolError, decode, is_host_message
from firmware_bridge.transport import Transport, open_transport, parse_url

ACK, NACK = 0x79, 0x1F
SYNC_ID, DATA_ID = 0x79, 0x04
GET, GET_ID, READ, GO, WRITE, ERASE = 0x00, 0x02, 0x11, 0x21, 0x31, 0x43
REPLY_TIMEOUT = 1.0
FOUND_WAITING = "it was found waiting in its ROM bootloader"  # --in-bootloader: maybe no firmware
QUIET_S = 0.05
"""How long the bus must stay silent before an AN3154 session: every application node sends STATUS at 100 Hz."""
SETTLE_S = 0.1
"""Time the target gets to reset into its ROM bootloader after ENTER_BOOTLOADER."""
PROBE_S = 0.1
"""How long a ROM bootloader gets to answer the sync probe sent before ENTER_BOOTLOADER."""
HEAR_S = 0.2
"""How long the target's application gets to be heard (STATUS every 10 ms) before ENTER_BOOTLOADER."""
P = ParamSpec("P")
R = TypeVar("R")


class FlashInterrupted(KeyboardInterrupt):
    """Ctrl-C or a termination signal ended a CAN flash between bootloader commands; the message says what the node
    was left with and how to recover. Raised from the interrupt, so the exit code stays the signal's."""


def whole(command: Callable[P, R]) -> Callable[P, R]:
    """An AN3154 command is never cut short by an interrupt: a ROM bootloader left inside one (a Write Memory
    waiting for its data) takes the next session's frames as that command's, and answers no sync."""

    @wraps(command)
    def held(*args: P.args, **kwargs: P.kwargs) -> R:
        with interrupts_held():
            return command(*args, **kwargs)

    return held


def sender(frame: Frame) -> tuple[str, str]:
    """(who, what) of a frame as the wheel protocol's id plan reads it: a node or another host, and the message."""
    try:
        d = decode(frame)
    except ProtocolError:
        return "an unknown sender", f"id 0x{frame.arbitration_id:03X}, {len(frame.data)} bytes"
    if is_host_message(frame):
        return "another host program", d.name
    return f"node {d.node}", d.name


def cross_talk(
    seen: list[tuple[str, str]], node: int, when: str, in_bootloader: bool = True, target_heard: bool = True
) -> FlashError:
    """The refusal when other traffic shares the bootloader bus: AN3154's ids are the application's too. With the
    target unheard, another node's traffic most likely means a wrong --node, which the refusal says first."""
    by_sender: dict[str, list[str]] = {}
    for who, what in seen:
        if what not in by_sender.setdefault(who, []):
            by_sender[who].append(what)
    who = ", ".join(f"{w} ({', '.join(m)})" for w, m in by_sender.items())
    nodes = [w for w in by_sender if w.startswith("node ")]
    wrong = (
        f" Node {node} itself was not heard: if {' or '.join(nodes)} is the robot to flash, give its number with"
        " --node; nothing was sent."
        if not target_heard and nodes
        else ""
    )
    return FlashError(
        f"refusing to flash node {node} over CAN: {when} the bus carried traffic from {who}.{wrong}"
        " The ROM bootloader's identifiers overlap the application's (its Get reply on id 0x000 is a broadcast"
        " ESTOP, id 0x043 is both node 3's STATUS and the Erase command), so other nodes would corrupt the flash"
        " and latch their e-stop."
        " Power the other robots off (or unplug them from the bus) and close other host programs, or give a bus"
        " with only this robot on it via --bootloader-bus; then flash again"
        + (f" (power-cycle node {node} first to leave its bootloader)." if in_bootloader else ".")
    )


def expect_quiet(bus: Transport, node: int, listen: float, target_ok: float, when: str) -> None:
    """Listen on the bus: a frame from anyone but `node` is cross-talk; `node` itself may talk for `target_ok` s.

    A finite `target_ok` means the target was sent ENTER_BOOTLOADER: talking later means it never reset.
    """
    in_bootloader = math.isfinite(target_ok)
    start = time.monotonic()
    seen: list[tuple[str, str]] = []
    heard = False
    while (left := start + listen - time.monotonic()) > 0:
        f = bus.recv(left)
        if f is None:
            continue
        who, what = sender(f)
        if who == f"node {node}":
            heard = True
            if time.monotonic() - start < target_ok:
                continue
            if in_bootloader:
                raise FlashError(
                    f"node {node} still runs its application {SETTLE_S:g} s after ENTER_BOOTLOADER ({what} seen):"
                    " it refuses while ARMED or when the magic is wrong. Stop whatever drives it (DISARM), check"
                    " `fwbridge monitor` for its ERROR, and flash again"
                )
        seen.append((who, what))
    if seen:
        raise cross_talk(seen, node, when, in_bootloader, heard or in_bootloader)


class An3154Host:
    """The host side of AN3154 on one transport; a frame on any id but the awaited reply's is cross-talk."""

    def __init__(
        self, transport: Transport, node: int, timeout: float = REPLY_TIMEOUT, found: str | None = None
    ) -> None:
        self.t = transport
        self.node = node
        self.timeout = timeout
        self.found = found  # what was seen of a node that may have no firmware (found waiting: --in-bootloader)
        self.erased: list[int] = []
        self.written = 0
        self.started = False  # Go acknowledged: set inside the held command, which an interrupt may end at its close

    def _reply(self, ident: int, what: str) -> bytes:
        deadline = time.monotonic() + self.timeout
        while (left := deadline - time.monotonic()) > 0:
            f = self.t.recv(left)
            if f is None:
                continue
            if f.arbitration_id != ident:
                raise cross_talk([sender(f)], self.node, f"while waiting for the bootloader's reply to {what},")
            return f.data
        raise FlashError(
            f"no AN3154 reply to {what} within {self.timeout} s. Is the node in its ROM bootloader and alone in"
            " bootloader mode on the bus (at the bootloader's bit rate)? Power-cycle it and flash again"
        )

    def _ack(self, ident: int, what: str) -> None:
        data = self._reply(ident, what)
        if len(data) != 1:
            raise cross_talk([sender(Frame(ident, data))], self.node, f"instead of an ACK to {what},")
        if data[:1] != bytes([ACK]):
            raise FlashError(f"{what}: bootloader answered {'NACK' if data[:1] == bytes([NACK]) else data.hex()}")

    @whole
    def sync(self) -> None:
        self.t.send(Frame(SYNC_ID, b""))
        self._ack(SYNC_ID, "sync (id 0x79)")

    @whole
    def get(self) -> tuple[int, bytes]:
        self.t.send(Frame(GET, b""))
        self._ack(GET, "Get")
        n = self._reply(GET, "Get length")[0]
        version = self._reply(GET, "Get version")[0]
        commands = bytes(self._reply(GET, "Get command")[0] for _ in range(n))
        self._ack(GET, "Get end")
        return version, commands

    @whole
    def get_id(self) -> int:
        """The product ID (AN3154 Get ID: ACK, the ID most significant byte first in one frame, ACK)."""
        self.t.send(Frame(GET_ID, b""))
        self._ack(GET_ID, "Get ID")
        pid = self._reply(GET_ID, "Get ID product ID")
        self._ack(GET_ID, "Get ID end")
        return int.from_bytes(pid, "big")

    def erase(self, pages: tuple[int, ...]) -> None:
        """Eight pages a command (AN3154), the image's last first (erase_chunks)."""
        for k, chunk in enumerate(erase_chunks(pages, 8)):
            self._erase(chunk, len(pages), k == 0)

    @whole
    def _erase(self, chunk: tuple[int, ...], of: int, first: bool) -> None:
        self.t.send(Frame(ERASE, bytes(chunk)))
        try:
            self._ack(ERASE, f"Erase pages {list(chunk)}")
        except FlashError as exc:
            raise erase_refused(chunk, of, first, str(exc), self.found) from None
        self.erased += chunk  # its first ACK: the bootloader has begun erasing them
        self._ack(ERASE, f"Erase pages {list(chunk)} done")

    @whole
    def write(self, address: int, block: bytes) -> None:
        self.t.send(Frame(WRITE, address.to_bytes(4, "big") + bytes([len(block) - 1])))
        self._ack(WRITE, f"Write 0x{address:08X}")
        for i in range(0, len(block), 8):
            self.t.send(Frame(DATA_ID, block[i : i + 8]))
            self._ack(WRITE, f"Write data 0x{address + i:08X}")
        self._ack(WRITE, f"Write 0x{address:08X} done")
        self.written += len(block)

    @whole
    def read(self, address: int, n: int) -> bytes:
        self.t.send(Frame(READ, address.to_bytes(4, "big") + bytes([n - 1])))
        self._ack(READ, f"Read 0x{address:08X}")
        out = bytearray()
        while len(out) < n:
            out += self._reply(READ, f"Read data 0x{address + len(out):08X}")
        self._ack(READ, f"Read 0x{address:08X} done")
        return bytes(out[:n])

    @whole
    def go(self, address: int) -> None:
        self.t.send(Frame(GO, address.to_bytes(4, "big")))
        self._ack(GO, f"Go 0x{address:08X}")
        self.started = True


def bootloader_answers(bus: Transport) -> bool:
    """Send AN3154's sync and listen: a 1-byte answer on id 0x79 is a ROM bootloader (node 9's IMU there has 8)."""
    bus.send(Frame(SYNC_ID, b""))
    answer = first_heard(bus, PROBE_S, lambda f: f if f.arbitration_id == SYNC_ID and len(f.data) == 1 else None)
    return answer is not None


def synced_bootloader_answers(bus: Transport, node: int) -> bool:
    """Get ID, for a bootloader that an interrupted session already synced: AN3154 does not say that one answers a
    second sync. Only with --in-bootloader, on a quiet bus: its id 0x002 is node 2's ESTOP to the application."""
    try:
        An3154Host(bus, node, PROBE_S).get_id()
    except FlashError:
        return False
    return True


def expect_bootloader(bus: Transport, node: int, in_bootloader: bool) -> None:
    """AN3154 replies carry no node number: the only bootloader the flasher may program is one it saw appear
    after its own ENTER_BOOTLOADER, unless the operator vouches (`in_bootloader`) that the one waiting is `node`."""
    waiting = bootloader_answers(bus) or (in_bootloader and synced_bootloader_answers(bus, node))
    if in_bootloader and not waiting:
        raise FlashError(
            f"no ROM bootloader answered the sync on {bus.url.text}; --in-bootloader expects node {node} to wait in"
            " its bootloader already (blank, or left there by a failed flash). Flash without --in-bootloader when"
            " its application runs"
        )
    if waiting and not in_bootloader:
        raise FlashError(
            f"refusing to flash node {node} over CAN: a ROM bootloader already answers on {bus.url.text}, before"
            " ENTER_BOOTLOADER was sent: a node left in its bootloader by a flash that failed or was refused, or a"
            " blank one. AN3154's replies carry no node number, so this flasher cannot tell which node it is and"
            f" would program it as node {node}. Power-cycle that node to leave its bootloader (a blank one stays"
            f" there: unplug it), or, if it is node {node} and alone on the bus, flash again with --in-bootloader"
        )


def check_target(bus: Transport, node: int, in_bootloader: bool) -> None:
    """ENTER_BOOTLOADER goes only to a node whose application is heard, so a wrong node number strands nothing;
    with `in_bootloader` that application must be silent, or the bootloader waiting is another node's."""

    def from_target(frame: Frame) -> str | None:
        who, what = sender(frame)
        return what if who == f"node {node}" else None

    seen = first_heard(bus, QUIET_S if in_bootloader else HEAR_S, from_target)
    if in_bootloader and seen is not None:
        raise FlashError(
            f"--in-bootloader: node {node} runs its application ({seen} seen on {bus.url.text}), so it is"
            " not in its bootloader; flash without --in-bootloader"
        )
    if not in_bootloader and seen is None:
        raise FlashError(
            f"node {node} was not heard on {bus.url.text} within {HEAR_S:g} s (its application sends STATUS every"
            f" 10 ms); nothing was sent to it. Check --node, the power and the bus's bit rate; if node {node} itself"
            " waits in its ROM bootloader (blank, or after a failed flash), flash it with --in-bootloader"
        )


def flash_can(
    url: str,
    address: int,
    data: bytes,
    node: int,
    bootloader_url: str | None = None,
    in_bootloader: bool = False,
) -> FlashResult:
    """Enter the bootloader, erase, write in 256-byte blocks, read every block back, go, check the version.

    `bootloader_url` names the bus at the ROM bootloader's bit rate when it differs from the application's; it is
    opened, and checked for a bootloader already waiting, before ENTER_BOOTLOADER. `in_bootloader`: the node
    already waits in its bootloader (no ENTER_BOOTLOADER). Refused (FlashError) while any other node or host is
    heard on the bus the bootloader session uses, or when a bootloader this call did not enter answers. An interrupt
    ends it between bootloader commands (FlashInterrupted), saying what the node was left with.
    """
    desc = check_image(address, data)
    for u in (url, bootloader_url):
        if u is not None and parse_url(u).scheme != "can":
            raise ValueError(f"transport {u!r}: expected a CAN bus URL, can:INTERFACE:CHANNEL")
    progress = Progress(node, len(data))
    with progress.reported():
        if bootloader_url is not None:
            with open_transport(bootloader_url) as bus:
                expect_quiet(bus, node, QUIET_S, math.inf, "on the bootloader bus before ENTER_BOOTLOADER")
                expect_bootloader(bus, node, in_bootloader)
            with open_transport(url) as app:
                check_target(app, node, in_bootloader)
                progress.enter(app, in_bootloader)
            with open_transport(bootloader_url) as bus:
                pages = _program(bus, progress, address, data, not in_bootloader)
            with open_transport(url) as app:
                version = wait_version(app, node, desc)
            return FlashResult(address, len(data), pages, version)
        with open_transport(url) as bus:
            expect_quiet(bus, node, QUIET_S, math.inf, "before ENTER_BOOTLOADER")
            check_target(bus, node, in_bootloader)
            expect_bootloader(bus, node, in_bootloader)
            progress.enter(bus, in_bootloader)
            pages = _program(bus, progress, address, data, not in_bootloader)
            version = wait_version(bus, node, desc)
        return FlashResult(address, len(data), pages, version)


@dataclass
class Progress:
    """What a CAN flash has done to its node so far, for the message when an interrupt ends it."""

    node: int
    size: int
    entered: bool = False
    host: An3154Host | None = None

    def enter(self, app: Transport, in_bootloader: bool) -> None:
        """ENTER_BOOTLOADER, unless the node already waits there; from here an interrupt leaves it in its bootloader."""
        self.entered = True
        if not in_bootloader:
            request_bootloader(app, self.node)

    @contextmanager
    def reported(self) -> Iterator[None]:
        try:
            yield
        except KeyboardInterrupt as stop:
            if not self.entered or isinstance(stop, FlashInterrupted):
                raise
            raise FlashInterrupted(f"interrupted ({str(stop) or 'Ctrl-C'}) {self.left()}") from stop

    def left(self) -> str:
        """What the node has and how to recover: the bootloader is between commands (each is held whole)."""
        again = (
            "run the same `fwbridge flash` with --in-bootloader added (the node alone on the bus), which flashes the"
            " bootloader waiting there"
        )
        if self.host is not None and self.host.started:
            return (
                f"after the image was written, verified and started (Go): node {self.node} runs it; check it with"
                " `fwbridge info`"
            )
        erased = sorted(self.host.erased) if self.host else []
        if not erased:
            return (
                f"with node {self.node} in its ROM bootloader and nothing erased: its firmware is whole. Power-cycle"
                f" it to run that firmware again, or, to flash it, {again}"
            )
        written = self.host.written
        what = "all written, not yet verified" if written == self.size else f"{written} of {self.size} bytes written"
        return (
            f"between two bootloader commands, after erasing pages {erased[0]}-{erased[-1]} ({what}): node"
            f" {self.node} has no whole firmware and waits in its ROM bootloader. To recover, {again}; a power-cycle"
            " leaves it in its bootloader"
        )


def _program(bus: Transport, progress: Progress, address: int, data: bytes, sync: bool) -> tuple[int, ...]:
    """AN3154 session once the bus is quiet: sync (unless the probe already did), Get, Get ID (a part of unknown page
    layout refused), erase, write, verify every block by read-back, Go; the pages erased."""
    node = progress.node
    expect_quiet(bus, node, SETTLE_S + QUIET_S, SETTLE_S, f"with node {node} in its bootloader,")
    host = progress.host = An3154Host(bus, node, found=None if sync else FOUND_WAITING)
    if sync:
        host.sync()
    host.get()
    pages = pages_for(address, len(data), check_part(host.get_id(), len(data), "CAN", host.found).page_size)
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
    return pages
