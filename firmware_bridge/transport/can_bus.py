"""CAN through any python-can interface; bus errors become TransportError so the host can stop and reconnect."""

from __future__ import annotations

import errno
import time

import can

from firmware_bridge.protocol import Frame
from firmware_bridge.transport.base import Transport, TransportError, TransportUrl, TransportUrlError

DEFAULT_BITRATE = 1_000_000
SEND_TIMEOUT_S = 0.2
SEND_RETRY_S = 0.001
"""Wait between tries while the interface's transmit queue is full (ENOBUFS; SocketCAN queues 10 by default)."""

LINK_LOST_ERRORS = {0x001: "TX timeout", 0x020: "no ACK (no other node on the bus?)", 0x040: "bus-off"}
"""SocketCAN's error classes (linux/can/error.h, in an error frame's id) that mean the link is gone. The others
(error warning and passive, protocol violations, lost arbitration, a restarted controller, an RX overflow)
CAN's own retransmission handles: they are counted, and a node whose STATUS stops anyway goes stale after
100 ms."""
ERROR_CLASS_INTERFACES = {"socketcan", "gs_usb", "virtual"}
"""Interfaces whose error frames carry those classes in their id (python-can 4.6.1). PCAN's carries its own codes
(1 = a bit error), so other interfaces' error frames are only counted: their lost links go stale, or their
drivers raise."""
_NEEDS_BITRATE = {"slcan", "pcan", "kvaser", "ixxat", "vector", "gs_usb", "canalystii", "nican"}


def _check_slcan_bitrate(url: TransportUrl, bitrate: object) -> None:
    """Refuse before the port opens a rate slcan cannot set: python-can checks after, so no adapter meant exit 1."""
    from can.interfaces.slcan import slcanBus

    if bitrate not in slcanBus._BITRATES:  # python-can's own table of the Lawicel S0-S9 rates
        rates = ", ".join(map(str, sorted(slcanBus._BITRATES)))
        raise TransportUrlError(
            f"{url.text}: cannot open CAN interface 'slcan': no bit rate {bitrate!r} on slcan; expected bitrate= one"
            f" of {rates}"
        )


class CanTransport(Transport):
    """Standard 11-bit data frames on a python-can Bus; error frames and BusState.ERROR raise TransportError."""

    def __init__(self, url: TransportUrl, bus: can.BusABC | None = None) -> None:
        self.url = url
        self._error_frames = 0
        if bus is not None:
            self.bus = bus
            return
        kwargs = dict(url.options)
        if url.interface in _NEEDS_BITRATE:
            kwargs.setdefault("bitrate", DEFAULT_BITRATE)
        if url.interface == "slcan":
            _check_slcan_bitrate(url, kwargs["bitrate"])
        try:
            self.bus = can.Bus(interface=url.interface, channel=url.channel, **kwargs)
        except (ValueError, TypeError, can.exceptions.CanInterfaceNotImplementedError) as exc:  # the URL's
            raise TransportUrlError(f"{url.text}: cannot open CAN interface {url.interface!r}: {exc}") from exc
        except can.CanError as exc:
            # python-can wraps an option its interface refuses (slcan's `sleep_after_open=abc`) the way
            # it wraps a port that does not open: the ValueError under it says which it is
            refused = isinstance(exc.__cause__, (ValueError, TypeError))
            error = TransportUrlError if refused else TransportError
            raise error(f"{url.text}: cannot open CAN interface {url.interface!r}: {exc}") from exc
        except (OSError, ImportError) as exc:
            raise TransportError(f"{url.text}: cannot open CAN interface {url.interface!r}: {exc}") from exc

    def send(self, frame: Frame) -> None:
        """One frame; a full transmit queue (a burst of stops to many robots) is waited out for SEND_TIMEOUT_S."""
        msg = can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False)
        deadline = time.monotonic() + SEND_TIMEOUT_S
        while True:
            try:
                self.bus.send(msg, timeout=max(0.0, deadline - time.monotonic()))
                return
            except (can.CanError, OSError) as exc:
                full = self.url.interface in ("socketcan", "virtual") and errno.ENOBUFS in (
                    getattr(exc, "error_code", None),
                    getattr(exc, "errno", None),
                )  # another driver's error_code is its own numbering
                if not full or time.monotonic() >= deadline:
                    raise TransportError(f"{self.url.text}: send failed: {exc}") from exc
            time.sleep(SEND_RETRY_S)

    def recv(self, timeout: float | None) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self._check_state()
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                msg = self.bus.recv(left)
            except (can.CanError, OSError) as exc:
                raise TransportError(f"{self.url.text}: receive failed: {exc}") from exc
            except ValueError:  # a garbled adapter line (python-can's slcan parses it unguarded)
                self._error_frames += 1
                continue
            if msg is None:
                return None
            if msg.is_error_frame:
                self._error_frames += 1
                lost = [what for bit, what in LINK_LOST_ERRORS.items() if msg.arbitration_id & bit]
                if lost and self.url.interface in ERROR_CLASS_INTERFACES:
                    raise TransportError(f"{self.url.text}: CAN error frame: {', '.join(lost)}")
                continue
            if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
                self._error_frames += 1
                continue
            return Frame(msg.arbitration_id, bytes(msg.data), msg.timestamp)

    def _check_state(self) -> None:
        try:
            state = self.bus.state
        except NotImplementedError:
            return
        if state is can.BusState.ERROR:
            raise TransportError(f"{self.url.text}: bus state ERROR (bus-off or no acknowledgement)")

    def bad_frames(self) -> int:
        return self._error_frames

    def close(self) -> None:
        try:
            self.bus.shutdown()
        except (can.CanError, OSError):
            pass
