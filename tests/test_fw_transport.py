"""Transport URLs, the UART transport over pyserial's loop://, and CAN error handling through python-can."""

from __future__ import annotations

import os
import time

import can
import pytest
from fw_helpers import bus_name

from firmware_bridge.framing import encode_frame
from firmware_bridge.protocol import Frame, encode
from firmware_bridge.transport import TransportError, TransportUrlError, open_transport, parse_url
from firmware_bridge.transport.can_bus import CanTransport


def test_url_forms_and_typed_options() -> None:
    u = parse_url("can:slcan:/dev/ttyACM0@115200?bitrate=500000&sleep_after_open=0.5&fd=false")
    assert (u.scheme, u.interface, u.channel) == ("can", "slcan", "/dev/ttyACM0@115200")
    assert u.options == {"bitrate": 500000, "sleep_after_open": 0.5, "fd": False}
    assert parse_url("can:socketcan:can0").channel == "can0"
    assert parse_url("uart:loop://").channel == "loop://"
    assert parse_url("uart:socket://localhost:7000").channel == "socket://localhost:7000"
    for bad in ("can:socketcan", "can::x", "tcp:1.2.3.4", "uart:", "virtual:lab"):
        with pytest.raises(ValueError, match="expected can:INTERFACE:CHANNEL"):
            parse_url(bad)


def test_an_option_without_a_value_is_refused_not_dropped() -> None:
    """`?bitrate=` was dropped, and the bus opened at the default 1 Mbit/s without a word: bad input, named."""
    for url, name in (
        ("can:slcan:/dev/ttyACM0?bitrate=", "bitrate"),
        ("uart:/dev/ttyUSB0?parity=E&baudrate", "baudrate"),
    ):
        with pytest.raises(ValueError, match=rf"option '{name}' has no value; expected NAME=VALUE after '\?'"):
            parse_url(url)


def test_an_option_given_twice_or_without_a_name_is_refused_not_resolved_silently() -> None:
    """`?bitrate=500000&bitrate=250000` kept the last without a word, `?=5` passed a nameless keyword to the
    interface (python-can's virtual bus took it), and a blank value (`%20`, `+`) is no value either."""
    for url, said in (
        ("can:slcan:/dev/ttyACM0?bitrate=500000&bitrate=250000", r"option 'bitrate' given twice; expected each once"),
        ("uart:/dev/ttyUSB0?baudrate=9600&parity=E&baudrate=9600", r"option 'baudrate' given twice"),
        ("can:virtual:x?=5", r"an option without a name \('=5'\); expected NAME=VALUE after '\?'"),
        ("can:slcan:/dev/ttyACM0?bitrate=%20", r"option 'bitrate' has no value"),
        ("can:slcan:/dev/ttyACM0?sleep_after_open=0&bitrate=+", r"option 'bitrate' has no value"),
    ):
        with pytest.raises(ValueError, match=said):
            parse_url(url)
    assert parse_url("can:slcan:/dev/ttyACM0?bitrate=%35%30%30000").options == {"bitrate": 500000}


def test_an_unknown_interface_is_bad_input_and_a_missing_port_a_failed_link() -> None:
    with pytest.raises(TransportUrlError, match="cannot open CAN interface 'nosuchbus'"):
        open_transport("can:nosuchbus:0")
    with pytest.raises(TransportError, match="cannot open serial port") as missing:
        open_transport("uart:/dev/does-not-exist")
    assert not isinstance(missing.value, ValueError), "a port that is not there is the link's failure (exit 1)"


def test_an_option_the_can_interface_refuses_is_bad_input_and_a_missing_port_a_failed_link() -> None:
    """An option slcan refuses is bad input: a bit rate not in its table before the port opens, another after it."""
    master, slave = os.openpty()
    try:
        tty = os.ttyname(slave)
        for options in ("bitrate=fast", "sleep_after_open=abc", "sleep_after_open=0&tty_baudrate=x"):
            with pytest.raises(TransportUrlError, match=rf"\?{options}: cannot open CAN interface 'slcan'"):
                open_transport(f"can:slcan:{tty}?{options}")  # the last, python-can wraps: a ValueError under it
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(TransportError, match="could not open port") as missing:
        open_transport("can:slcan:/dev/does-not-exist?sleep_after_open=0")
    assert not isinstance(missing.value, ValueError), "a port that is not there is the link's failure (exit 1)"


@pytest.mark.parametrize("bitrate", ["fast", "123", "2000000"])
def test_an_slcan_bit_rate_it_cannot_set_is_bad_input_whether_or_not_the_port_opens(bitrate: str) -> None:
    """docs/bridge.md's `bitrate=fast` example: python-can checks the rate after opening the port, so without the
    adapter it was "could not open port", exit 1; the rates are python-can's own table."""
    from can.interfaces.slcan import slcanBus

    with pytest.raises(TransportUrlError, match=rf"no bit rate .*{bitrate}.* on slcan; expected bitrate= one of") as e:
        open_transport(f"can:slcan:/dev/does-not-exist?bitrate={bitrate}&sleep_after_open=0")
    assert all(str(rate) in str(e.value) for rate in slcanBus._BITRATES)
    with pytest.raises(TransportError, match="could not open port") as missing:
        open_transport("can:slcan:/dev/does-not-exist?bitrate=125000&sleep_after_open=0")
    assert not isinstance(missing.value, ValueError), "a rate slcan sets, on a port that is not there: the link's"


def test_uart_url_options_reach_the_port_and_unknown_ones_are_refused() -> None:
    t = open_transport("uart:loop://?baudrate=230400&parity=E&stopbits=2")
    try:
        assert (t.port.baudrate, t.port.parity, t.port.stopbits) == (230400, "E", 2)
    finally:
        t.close()
    with pytest.raises(TransportUrlError, match=r"unexpected keyword arguments: \{'baud': 230400\}; expected options"):
        open_transport("uart:loop://?baud=230400")
    with pytest.raises(TransportUrlError, match=r"Not a valid parity: 'X'"):
        open_transport("uart:loop://?parity=X")
    with pytest.raises(TransportUrlError, match="expected no timeout option"):
        open_transport("uart:loop://?timeout=1")


@pytest.mark.skipif(os.name != "posix", reason="pyserial's exclusive open is POSIX only")
def test_a_uart_already_open_is_refused_to_a_second_program_until_closed() -> None:
    """Two programs on one port (a monitor beside a drive) each lost bytes, and the robot e-stopped (LINK_LOST)."""
    master, slave = os.openpty()
    try:
        url = f"uart:{os.ttyname(slave)}"
        first = open_transport(url)
        with pytest.raises(TransportError, match="cannot open serial port .*exclusively lock.*another program has it"):
            open_transport(url)
        first.close()
        open_transport(url).close()
        open_transport(f"{url}?exclusive=false").close()  # asked for by the URL: shared
    finally:
        os.close(master)
        os.close(slave)


def test_uart_loopback_counts_bad_frames_and_keeps_good_ones() -> None:
    t = open_transport("uart:loop://")
    good = encode("HEARTBEAT", 0, Counter=7, ProtoMajor=1)
    bad = bytearray(encode_frame(good))
    bad[-2] ^= 0xFF
    t.port.write(bytes(bad) + encode_frame(good) + b"\x13\x37\x00")
    got = t.recv(0.2)
    assert got == good and t.recv(0.05) is None
    assert t.bad_frames() == 2
    t.close()


def test_virtual_can_round_trip_and_standard_ids_only() -> None:
    name = bus_name("t")
    a, b = open_transport(f"can:virtual:{name}"), open_transport(f"can:virtual:{name}")
    raw = can.Bus(interface="virtual", channel=name)
    try:
        a.send(Frame(0x123, b"\x01\x02"))
        assert b.recv(0.2) == Frame(0x123, b"\x01\x02")
        raw.send(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x00"))
        assert b.recv(0.05) is None and b.bad_frames() == 1, "extended frames are not ours"
        raw.send(can.Message(is_error_frame=True, arbitration_id=0x004, data=bytes([0, 0x04, 0, 0, 0, 0, 0, 0])))
        raw.send(can.Message(is_error_frame=True))  # an interface that carries no error class
        a.send(Frame(0x124, b"\x03"))
        assert b.recv(0.2) == Frame(0x124, b"\x03"), "a controller's error warning is counted, not a lost link"
        assert b.bad_frames() == 3
        raw.send(can.Message(is_error_frame=True, arbitration_id=0x040 | 0x004))
        with pytest.raises(TransportError, match="error frame: bus-off"):
            b.recv(0.2)
    finally:
        for x in (a, b):
            x.close()
        raw.shutdown()


def test_a_remote_frame_is_counted_never_taken_for_a_data_frame() -> None:
    """The wheel protocol has no remote frames: one on a STATUS id is no STATUS (it carries no data) and is counted."""
    name = bus_name("rtr")
    t = open_transport(f"can:virtual:{name}")
    raw = can.Bus(interface="virtual", channel=name)
    try:
        raw.send(can.Message(arbitration_id=0x041, is_extended_id=False, is_remote_frame=True, dlc=8))
        assert t.recv(0.05) is None and t.bad_frames() == 1
    finally:
        t.close()
        raw.shutdown()


def test_a_full_transmit_queue_is_waited_out_and_a_lasting_one_fails() -> None:
    """SocketCAN queues 10 frames and then refuses at once (ENOBUFS): the stops to many robots at exit burst."""
    import errno

    class Queue(can.BusABC):
        def __init__(self, full_for: int) -> None:
            super().__init__(channel="x")
            self.full_for, self.sent = full_for, []

        def send(self, msg, timeout=None) -> None:
            if self.full_for:
                self.full_for -= 1
                raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
            self.sent.append(msg.arbitration_id)

        def _recv_internal(self, timeout):
            return None, False

    busy = Queue(full_for=3)
    CanTransport(parse_url("can:virtual:x"), bus=busy).send(Frame(0x021, b"\x00" * 8))
    assert busy.sent == [0x021] and busy.full_for == 0
    with pytest.raises(TransportError, match="No buffer space"):
        CanTransport(parse_url("can:virtual:x"), bus=Queue(full_for=10**6)).send(Frame(0x021, b"\x00" * 8))


def test_bus_state_error_raises() -> None:
    class Broken(can.BusABC):
        state = can.BusState.ERROR

        def __init__(self) -> None:
            super().__init__(channel="x")

        def send(self, msg, timeout=None) -> None:
            raise can.CanOperationError("no ACK")

        def _recv_internal(self, timeout):
            return None, False

    t = CanTransport(parse_url("can:virtual:x"), bus=Broken())
    with pytest.raises(TransportError, match="bus state ERROR"):
        t.recv(0.01)
    with pytest.raises(TransportError, match="send failed: no ACK"):
        t.send(Frame(1, b""))
    t.close()


def test_garbled_adapter_line_is_counted_not_fatal() -> None:
    class Garbled(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="g")
            self.calls = 0

        def send(self, msg, timeout=None) -> None:
            pass

        def _recv_internal(self, timeout):
            self.calls += 1
            if self.calls == 1:
                raise ValueError("invalid literal for int() with base 16: 'q1'")
            return can.Message(arbitration_id=0x41, data=bytes(8), is_extended_id=False), False

    t = CanTransport(parse_url("can:slcan:x"), bus=Garbled())
    assert t.recv(0.1) == Frame(0x41, bytes(8))
    assert t.bad_frames() == 1
    t.close()


def test_emulated_adapter_drops_output_when_nobody_reads() -> None:
    from firmware_bridge.emulator.links import _Pty

    pty = _Pty()
    try:
        start = time.monotonic()
        pty.write(b"t0418" + b"00" * 8 + b"\r" * 1_000_000, patience=0.01)
        assert pty.overruns == 1 and time.monotonic() - start < 1.0
    finally:
        pty.close()


def test_a_uart_drops_what_the_port_held_before_it_opened_and_starts_with_a_delimiter() -> None:
    """Stale bytes at open are old frames (a pty keeps 20 KiB of them), which pyserial's open drops; noise before
    the first frame would merge with it at the node, so it goes out behind 0x00, which the framing reads as an
    empty frame."""
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    stale = encode_frame(encode("STATUS", 1, State=1, HostSeen=0, Faults=0, LastSeq=0, Uptime=5))
    os.write(master, stale)
    t = open_transport(f"uart:{os.ttyname(slave)}")
    try:
        assert t.recv(0.1) is None, "the frame from before the open was dropped"
        first, second = Frame(0x091, b""), Frame(0x091, b"")
        t.send(first)
        t.send(second)
        time.sleep(0.05)
        assert os.read(master, 100) == b"\x00" + encode_frame(first) + encode_frame(second)
        os.write(master, stale)
        assert t.recv(0.2) is not None, "frames after the open are read"
    finally:
        t.close()
        os.close(master)
        os.close(slave)


def test_a_uart_wired_for_flashing_opens_with_its_board_running() -> None:
    """pyserial asserts DTR and RTS at open, which on a board wired for `fwbridge flash --reset dtr --boot0 rts`
    holds NRST low: the link saw a silent node. reset= and boot0= open at the run levels instead."""
    import os

    master, slave = os.openpty()
    try:
        lines = []
        for options in ("", "?reset=dtr&boot0=rts", "?reset=rts&boot0=dtr"):  # one at a time: each locks the port
            with open_transport(f"uart:{os.ttyname(slave)}{options}") as t:
                lines.append((t.port.dtr, t.port.rts))
        assert lines[0] == (True, True), "pyserial's default, without the options"
        assert lines[1] == (False, True), "NRST released, BOOT0 low"
        assert lines[2] == (True, False)
        for bad, said in (("reset=dtr", "reset without boot0: expected both"), ("reset=dtr&boot0=dtr", "both 'dtr'"),
                          ("reset=cts&boot0=rts", "reset 'cts': expected one of dtr, rts")):  # fmt: skip
            with pytest.raises(TransportError, match=said):
                open_transport(f"uart:{os.ttyname(slave)}?{bad}")
    finally:
        os.close(master)
        os.close(slave)


def test_error_frames_of_an_interface_with_its_own_codes_are_only_counted() -> None:
    """PCAN puts its own codes in an error frame's id (1 = a bit error): read as SocketCAN's, that was a TX timeout."""

    class Pcan(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="PCAN_USBBUS1")
            self.queue = [
                can.Message(is_error_frame=True, arbitration_id=0x001),
                can.Message(arbitration_id=0x041, is_extended_id=False),
            ]

        def send(self, msg, timeout=None) -> None:
            pass

        def _recv_internal(self, timeout):
            return (self.queue.pop(0) if self.queue else None), False

    t = CanTransport(parse_url("can:pcan:PCAN_USBBUS1"), bus=Pcan())
    try:
        assert t.recv(0.1).arbitration_id == 0x041 and t.bad_frames() == 1
    finally:
        t.close()


def test_a_serial_driver_error_on_either_side_is_the_links_transport_error() -> None:
    """The host stops and reconnects on TransportError: an OSError from a write (an unplugged USB adapter) and the
    TypeError pyserial raises when its port is closed under a read must both become one, not escape as themselves."""
    from firmware_bridge.transport.uart import UartTransport

    class Unplugged:
        timeout = 0.0
        in_waiting = 0

        def write(self, data: bytes) -> int:
            raise OSError(5, "Input/output error")

        def read(self, n: int) -> bytes:
            raise TypeError("'NoneType' object cannot be interpreted as an integer")

        def close(self) -> None:
            pass

    t = UartTransport(parse_url("uart:/dev/ttyUSB0"), port=Unplugged())
    with pytest.raises(TransportError, match=r"uart:/dev/ttyUSB0: write failed: \[Errno 5\]"):
        t.send(Frame(0x091, b""))
    with pytest.raises(TransportError, match="uart:/dev/ttyUSB0: read failed"):
        t.recv(0.05)
