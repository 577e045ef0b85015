"""UART flashing with stm32loader's Stm32Bootloader as a library over pyserial (AN3155)."""

from __future__ import annotations

import logging
import termios
import time

import serial
from stm32loader.bootloader import CommandError, Stm32Bootloader

from firmware_bridge.flash import (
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
from firmware_bridge.protocol import Frame, ProtocolError, decode
from firmware_bridge.transport import Transport, open_transport
from firmware_bridge.transport.uart import check_lines, drive_line

log = logging.getLogger(__name__)
HEAR_S = 0.2
"""How long the robot's application gets to be heard (STATUS every 10 ms) before ENTER_BOOTLOADER."""


class BootloaderPort:
    """What stm32loader needs from a connection: read, write, timeout, and flush_input_buffer."""

    def __init__(self, port: serial.SerialBase) -> None:
        self.port = port

    @property
    def timeout(self) -> float | None:
        return self.port.timeout

    @timeout.setter
    def timeout(self, value: float | None) -> None:
        self.port.timeout = value

    def read(self, n: int = 1) -> bytes:
        return self.port.read(n)

    def write(self, data: bytes) -> int | None:
        return self.port.write(data)

    def flush_input_buffer(self) -> None:
        self.port.reset_input_buffer()


class ModemLinePort(BootloaderPort):
    """Adds RESET and BOOT0 on DTR/RTS as stm32loader's SerialConnection wires them: reset active low, BOOT0 high."""

    def __init__(self, port: serial.SerialBase, reset: str, boot0: str) -> None:
        super().__init__(port)
        self.reset_line, self.boot0_line = reset, boot0

    def enable_reset(self, enable: bool = True) -> None:
        drive_line(self.port, self.reset_line, "reset", enable)

    def enable_boot0(self, enable: bool = True) -> None:
        drive_line(self.port, self.boot0_line, "boot0", enable)


def has_modem_lines(port: serial.SerialBase) -> bool:
    """False on a pty or a socket: the RTS/DTR ioctls fail there."""
    try:
        port.dtr = port.dtr
        port.rts = port.rts
    except (OSError, serial.SerialException, AttributeError, ValueError):
        return False
    return True


def bootloader_port(port: serial.SerialBase, reset: str | None, boot0: str | None) -> BootloaderPort:
    """Reset/BOOT0 on modem lines when asked and present; otherwise both are no-ops (a pty, a socket)."""
    check_lines(reset, boot0)
    if reset is None:
        return BootloaderPort(port)
    if not has_modem_lines(port):
        log.warning("%s has no modem-control lines; reset and boot0 are no-ops", port.port)
        return BootloaderPort(port)
    return ModemLinePort(port, reset, boot0)


def heard_node(app: Transport) -> int | None:
    """The node number the application on the link sends with (a UART reaches one robot), or None if none is heard."""

    def node_of(frame: Frame) -> int | None:
        try:
            return decode(frame).node
        except ProtocolError:
            return None

    return first_heard(app, HEAR_S, node_of)


ERASE_CHUNK = 16
"""Pages per AN3155 Erase: stm32loader waits one port timeout (1 s) for its single ACK, and an F103 erases a page
in 20-40 ms, so all the pages of a 40 KiB image in one command timed out (one command names 255 at most too)."""


def open_bootloader_port(port_url: str, baudrate: int) -> serial.SerialBase:
    """8E1 as AN3155 requires; a pty refuses parity settings (and ignores parity), so it gets 8N1."""
    try:
        return serial.serial_for_url(port_url, baudrate=baudrate, parity=serial.PARITY_EVEN, timeout=1.0)
    except (serial.SerialException, OSError, termios.error) as exc:
        log.warning("%s refuses even parity (%s); using 8N1 as on a pty", port_url, exc)
    try:
        return serial.serial_for_url(port_url, baudrate=baudrate, timeout=1.0)
    except (serial.SerialException, OSError, termios.error) as exc:
        raise FlashError(f"{port_url}: cannot open for the bootloader: {exc}") from exc


def flash_uart(
    port_url: str,
    address: int,
    data: bytes,
    node: int,
    reset: str | None = None,
    boot0: str | None = None,
    baudrate: int = 115200,
) -> FlashResult:
    """Enter the bootloader, check the part (Get ID), erase, write, verify, go, then wait for the new version."""
    desc = check_image(address, data)
    check_lines(reset, boot0)
    joint = "&" if "?" in port_url else "?"
    app_url = f"uart:{port_url}" if reset is None else f"uart:{port_url}{joint}reset={reset}&boot0={boot0}"
    with open_transport(app_url) as app:  # the lines at their run levels, else it would hold a wired board in reset
        heard = heard_node(app)
        if heard is not None and heard != node:
            raise FlashError(
                f"{port_url}: the robot there is node {heard}, not node {node}; nothing was sent. Give its node"
                " number with --node"
            )
        if heard is not None:  # as on CAN: a ROM bootloader waiting takes its baud rate from the first byte it hears
            request_bootloader(app, node)
            time.sleep(0.1)
    ser = open_bootloader_port(port_url, baudrate)
    try:
        bl = Stm32Bootloader(bootloader_port(ser, reset, boot0), device_family="F1", verbosity=0)
        bl.reset_from_system_memory()
        bl.get()
        found = None if heard is not None else "no application was heard on the port"  # blank, or silent
        pages = pages_for(address, len(data), check_part(bl.get_id(), len(data), "USART", found).page_size)
        for k, chunk in enumerate(erase_chunks(pages, ERASE_CHUNK)):
            try:
                bl.erase_memory(list(chunk))
            except CommandError as exc:
                raise erase_refused(chunk, len(pages), k == 0, str(exc), found) from None
        bl.write_memory_data(address, data)
        read = bytes(bl.read_memory_data(address, len(data)))
        bad = first_mismatch(read, data)
        if bad is not None:
            raise verify_failed(address, bad, read, data)
        bl.go(address)
    except CommandError as exc:
        why = (
            f"node {node}'s application was heard and sent ENTER_BOOTLOADER: if it refused (ERROR NOT_IDLE while"
            " ARMED, see `fwbridge monitor`), DISARM it; else check the wiring and baud rate"
            if heard is not None
            else "no application was heard on the port either, so none was sent ENTER_BOOTLOADER: check the wiring,"
            " the power and the baud rate; on a board without RTS/DTR wiring, hold BOOT0 high and reset by hand"
        )
        raise FlashError(
            f"{port_url}: ROM bootloader did not answer as AN3155 says ({exc}). {why}; then run the flash again"
        ) from exc
    finally:
        ser.close()
    with open_transport(app_url) as app:
        version = wait_version(app, node, desc)
    return FlashResult(address, len(data), pages, version)
