"""The wheel protocol over a UART with pyserial: COBS frames with CRC16 (see firmware_bridge.framing)."""

from __future__ import annotations

import os
import time
from collections import deque

import serial

from firmware_bridge.framing import DELIMITER, FrameDecoder, encode_frame
from firmware_bridge.protocol import Frame
from firmware_bridge.transport.base import Transport, TransportError, TransportUrl, TransportUrlError

DEFAULT_BAUDRATE = 115200
LINES = ("dtr", "rts")


def drive_line(port: serial.SerialBase, line: str, role: str, enable: bool) -> None:
    """Enable NRST ("reset") or BOOT0 ("boot0") on DTR or RTS, as stm32loader's SerialConnection wires them:
    reset enabled with its line asserted, BOOT0 enabled with its line released."""
    setattr(port, line, enable if role == "reset" else not enable)


def check_lines(reset: str | None, boot0: str | None, option: str = "--{}") -> None:
    """stm32loader drives NRST and BOOT0 as a pair: one line alone would silently drive neither.

    `option` spells the setting's name as the user gave it: `--reset` on fwbridge flash, `reset=` in a URL.
    """
    name = option.format
    for key, line in (("reset", reset), ("boot0", boot0)):
        if line is not None and line not in LINES:
            raise ValueError(f"{name(key)} {line!r}: expected one of {', '.join(LINES)}")
    if (reset is None) != (boot0 is None):
        given, missing = (name("reset"), name("boot0")) if boot0 is None else (name("boot0"), name("reset"))
        raise ValueError(
            f"{given} without {missing}: expected both (the lines wired to NRST and BOOT0), or neither"
            " (the application's ENTER_BOOTLOADER then does the reset)"
        )
    if reset is not None and reset == boot0:
        raise ValueError(f"{name('reset')} and {name('boot0')} are both {reset!r}: expected two different lines")


class UartTransport(Transport):
    """Framed frames over any pyserial URL (a device path, a pty, loop://, socket://)."""

    def __init__(self, url: TransportUrl, port: serial.SerialBase | None = None) -> None:
        self.url = url
        self.decoder = FrameDecoder()
        self._pending: deque[Frame] = deque()
        self._started = False  # the first frame sent after opening goes out behind a delimiter
        if port is not None:
            self.port = port
            return
        if "timeout" in url.options:
            raise TransportUrlError(
                f"{url.text}: the transport sets the port's timeout itself; expected no timeout option"
            )
        # exclusive: a second program on the port (a monitor beside a drive) fails to open it, instead of both
        # losing bytes until the robot e-stops (LINK_LOST); POSIX only, in pyserial
        options = {"baudrate": DEFAULT_BAUDRATE, **({"exclusive": True} if os.name == "posix" else {}), **url.options}
        reset, boot0 = options.pop("reset", None), options.pop("boot0", None)
        try:
            check_lines(reset, boot0, "{}")
        except ValueError as exc:
            raise TransportUrlError(f"{url.text}: {exc}") from None
        try:
            self.port = serial.serial_for_url(url.channel, timeout=0, do_not_open=True, **options)
            if reset is not None:  # pyserial asserts both lines at open, which holds such a board in reset
                drive_line(self.port, reset, "reset", False)
                drive_line(self.port, boot0, "boot0", False)  # run from flash
            self.port.open()
        except (serial.SerialException, OSError) as exc:
            held = "; another program has it open (a monitor, a drive, a run)" if "exclusively lock" in str(exc) else ""
            raise TransportError(f"{url.text}: cannot open serial port {url.channel!r}: {exc}{held}") from exc
        except ValueError as exc:  # pyserial's word for an option it does not know or a value it refuses
            raise TransportUrlError(
                f"{url.text}: {exc}; expected options among pyserial's (baudrate, bytesize, parity, stopbits, "
                "xonxoff, rtscts, dsrdtr, exclusive, and reset and boot0 for the lines fwbridge flash drives) with "
                "values it accepts"
            ) from exc

    def send(self, frame: Frame) -> None:
        """One frame; the first after opening is preceded by 0x00, ending any partial bytes the node saw at open."""
        data = encode_frame(frame) if self._started else DELIMITER + encode_frame(frame)
        self._started = True
        try:
            self.port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise TransportError(f"{self.url.text}: write failed: {exc}") from exc

    def recv(self, timeout: float | None) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._pending:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None
            try:
                self.port.timeout = 0.005 if left is None else min(left, 0.005)
                first = self.port.read(1)
                data = first + self.port.read(self.port.in_waiting) if first else b""
            except (serial.SerialException, OSError, TypeError) as exc:
                raise TransportError(f"{self.url.text}: read failed: {exc}") from exc
            if data:
                self._pending.extend(self.decoder.feed(data, time.time()))
        return self._pending.popleft()

    def bad_frames(self) -> int:
        return self.decoder.stats.bad

    def close(self) -> None:
        try:
            self.port.close()
        except (serial.SerialException, OSError):
            pass
