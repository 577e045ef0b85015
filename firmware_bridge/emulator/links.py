"""Emulator threads that put Devices on a wire: a python-can bus, a UART pty, or an SLCAN adapter on a pty."""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from abc import ABC, abstractmethod
from collections.abc import Iterable, Sequence

from firmware_bridge.emulator.device import Device
from firmware_bridge.emulator.firmware import PHYSICS_DT
from firmware_bridge.emulator.slcan import SlcanDevice
from firmware_bridge.framing import encode_frame
from firmware_bridge.protocol import Frame
from firmware_bridge.transport import Transport, TransportError, open_transport

MAX_STALL_S = 0.05
"""Longest stretch of wall time one loop turn may cover; more means the whole process was frozen."""


class EmulatorLink(ABC, threading.Thread):
    """Runs devices in real time: wait for input up to the next physics tick, then advance every device."""

    def __init__(self, devices: Sequence[Device], name: str) -> None:
        threading.Thread.__init__(self, name=name, daemon=True)
        self.devices = list(devices)
        self._halt = threading.Event()
        self.error: BaseException | None = None
        self.lost = 0.0
        self._last = time.monotonic()

    def clock(self) -> float:
        """Emulated time: wall time less stalls beyond MAX_STALL_S.

        A host and an in-process emulator freeze together (GC, CPU throttling); a real MCU would not, so
        without this the emulated watchdog would punish the host for the emulator's own lost time.
        """
        real = time.monotonic()
        gap = real - self._last
        if gap > MAX_STALL_S:
            self.lost += gap - MAX_STALL_S
        self._last = real
        return real - self.lost

    def run(self) -> None:
        self._last = time.monotonic()
        try:
            next_tick = self.clock()
            while not self._halt.is_set():
                self._wait_input(max(0.0, next_tick - self.clock()))
                now = self.clock()
                if now >= next_tick:
                    next_tick = max(next_tick + PHYSICS_DT, now - 0.05)
                    self._send(self._on_wire((d, d.poll(now)) for d in self.devices))
        except BaseException as exc:  # noqa: BLE001 - reported to whoever owns the thread
            self.error = exc
        finally:
            self._close()

    def _on_wire(self, outputs: Iterable[tuple[Device, list[Frame]]]) -> list[Frame]:
        """Devices' frames, with what the others answer (_heard), for one write: one write a frame, each waiting
        out a slow reader, let three nodes' STATUS on one link fall 650-790 ms apart."""
        return [f for source, frames in outputs for f in self._heard(source, frames)]

    def _heard(self, source: Device, frames: list[Frame]) -> list[Frame]:
        """A device's frames as the wire carries them, each followed by what the link's other devices answer: a
        link with several devices is one CAN bus, so they hear them too.

        No cycle is possible: the application answers only HOST ids and the ROM bootloader only its command
        ids, and the bootloader's replies to application frames land on ids the application does not take.
        """
        if len(self.devices) == 1:
            return frames
        wire: list[Frame] = []
        pending = [(source, f) for f in frames]
        while pending:
            src, f = pending.pop(0)
            wire.append(f)
            now = self.clock()
            for d in self.devices:
                if d is not src:
                    pending.extend((d, reply) for reply in d.on_frame(f, now))
        return wire

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread and release the wire (also when the thread never started)."""
        self._halt.set()
        if self.ident is None:
            self._close()
        elif self.is_alive():
            self.join(timeout)

    @abstractmethod
    def _wait_input(self, timeout: float) -> None: ...

    @abstractmethod
    def _send(self, frames: list[Frame]) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...


class CanEmulator(EmulatorLink):
    """Devices on a python-can bus (`virtual` in-process, or any interface the URL names)."""

    def __init__(self, devices: Sequence[Device], url: str) -> None:
        super().__init__(devices, f"emulator {url}")
        self.url = url
        self.transport: Transport = open_transport(url)

    def _wait_input(self, timeout: float) -> None:
        try:
            frame = self.transport.recv(timeout)
        except TransportError:
            self._halt.wait(timeout)  # an emulated node misses what a bus error hides; no busy loop
            return
        while frame is not None:
            now = self.clock()
            self._send(self._on_wire((d, d.on_frame(frame, now)) for d in self.devices))
            frame = self.transport.recv(0)

    def _send(self, frames: list[Frame]) -> None:
        for f in frames:
            self.transport.send(f)

    def _close(self) -> None:
        self.transport.close()


class _Pty:
    """A pty pair in raw mode; the slave stays open here so a client may come and go without EIO."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.overruns = 0

    def read(self, timeout: float) -> bytes:
        ready, _, _ = select.select([self.master], [], [], timeout)
        if not ready:
            return b""
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, data: bytes, patience: float = 0.05) -> None:
        """Write, waiting up to `patience` for a slow reader; then drop the rest, as an adapter overruns."""
        view = memoryview(data)
        while view:
            try:
                view = view[os.write(self.master, view) :]
            except BlockingIOError:
                _, ready, _ = select.select([], [self.master], [], patience)
                if not ready:
                    self.overruns += 1
                    return

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class UartPtyEmulator(EmulatorLink):
    """One device behind a pty that speaks the framed UART protocol, or AN3155 while in the bootloader."""

    def __init__(self, device: Device) -> None:
        super().__init__([device], "emulator uart pty")
        self.pty = _Pty()
        self.path = self.pty.path

    def _wait_input(self, timeout: float) -> None:
        data = self.pty.read(timeout)
        if data:
            out = self.devices[0].on_bytes(data, self.clock())
            if out:
                self.pty.write(out)

    def _send(self, frames: list[Frame]) -> None:
        if frames:
            self.pty.write(b"".join(encode_frame(f) for f in frames))

    def _close(self) -> None:
        self.pty.close()


class SlcanPtyEmulator(EmulatorLink):
    """Devices on a CAN bus behind an emulated Lawicel SLCAN adapter on a pty (python-can's slcan talks to it)."""

    def __init__(self, devices: Sequence[Device]) -> None:
        super().__init__(devices, "emulator slcan pty")
        self.pty = _Pty()
        self.path = self.pty.path
        self.adapter = SlcanDevice()

    def _wait_input(self, timeout: float) -> None:
        data = self.pty.read(timeout)
        if not data:
            return
        reply, frames = self.adapter.feed(data)
        if reply:
            self.pty.write(reply)
        now = self.clock()
        self._send(self._on_wire((d, d.on_frame(f, now)) for f in frames for d in self.devices))

    def _send(self, frames: list[Frame]) -> None:
        if frames and self.adapter.open:
            self.pty.write(b"".join(self.adapter.encode(f) for f in frames))

    def _close(self) -> None:
        self.pty.close()
