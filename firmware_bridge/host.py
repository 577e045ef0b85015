"""The host end of one bus or serial link: a reader thread, per-node views, heartbeat, and fail-safe reconnects."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_bridge.protocol import (
    PROTO_MAJOR,
    PROTOCOL_HASH,
    Decoded,
    Frame,
    ProtocolError,
    choice,
    decode,
    encode,
    label,
)
from firmware_bridge.protocol.params import ParamSpec, param
from firmware_bridge.transport import Transport, TransportError, open_transport

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 0.1
REQUEST_RETRY_S = 0.25
"""How long the host waits for FW_VERSION or PARAM_RESP before asking again, within the request's timeout."""
STALE_AFTER_S = 0.1
RECONNECT_PERIOD_S = 0.2
FLOAT32_MAX = 3.4028234663852886e38  # PARAM_REQ's Value
RESULT = {r: choice("PARAM_RESP", "Result", r) for r in ("OK", "UNKNOWN_PARAM", "OUT_OF_RANGE")}

FeedbackListener = Callable[["NodeView"], None]


class HandshakeError(RuntimeError):
    """The node is absent or speaks another protocol; the host refuses to drive it."""


@dataclass
class NodeView:
    """What the host last heard from one node; times are host monotonic seconds."""

    node: int
    status: dict[str, Any] | None = None
    status_time: float = -1.0
    version: dict[str, Any] | None = None
    ticks: tuple[int, int, int, int] | None = None
    wheel_vel: tuple[float, float, float, float] | None = None
    imu: dict[str, Any] | None = None
    errors: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=64))
    error_count: int = 0
    params: dict[int, dict[str, Any]] = field(default_factory=dict)
    frames: int = 0
    listeners: list[FeedbackListener] = field(default_factory=list)
    changed: threading.Condition = field(default_factory=threading.Condition)

    def on(self, d: Decoded, now: float) -> None:
        s = d.signals
        with self.changed:
            self.frames += 1
            if d.name == "STATUS":
                self.status, self.status_time = s, now
            elif d.name == "WHEEL_TICKS":
                self.ticks = (s["TicksFL"], s["TicksFR"], s["TicksRL"], s["TicksRR"])
            elif d.name == "WHEEL_VEL":
                self.wheel_vel = (s["VelFL"], s["VelFR"], s["VelRL"], s["VelRR"])
            elif d.name == "IMU":
                self.imu = s
            elif d.name == "FW_VERSION":
                self.version = s
            elif d.name == "ERROR":
                self.errors.append(s)
                self.error_count += 1
            elif d.name == "PARAM_RESP":
                self.params[int(s["ParamId"])] = s
            self.changed.notify_all()
        if d.name == "IMU":
            for fn in list(self.listeners):
                fn(self)  # an exception here reaches HostLink's read loop, which fails the link


class HostLink:
    """Owns one transport. Never retries a frame; on a link error it reports a fault, reopens, and sends stop."""

    def __init__(
        self,
        url: str,
        opener: Callable[[str], Transport] = open_transport,
        heartbeat: bool = True,
        stale_after: float | None = None,
    ) -> None:
        """stale_after (s) None takes STALE_AFTER_S."""
        self.url = url
        self._opener = opener
        self._reconnect_failure: str | None = None  # the last reopen's failure, said once until it changes
        self.stale_after = STALE_AFTER_S if stale_after is None else stale_after
        self.nodes: dict[int, NodeView] = {}
        self.fault: str | None = None
        self.last_fault: str | None = None  # the latest link fault, kept after the link is back
        self.bus_errors = 0
        self.reconnects = 0
        self.decode_errors = 0
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._transport: Transport | None = opener(url)
        self._reader = threading.Thread(target=self._read_loop, name=f"hostlink {url}", daemon=True)
        self._heart = threading.Thread(target=self._heartbeat_loop, name=f"heartbeat {url}", daemon=True)
        self._reader.start()
        if heartbeat:
            self._heart.start()

    def view(self, node: int) -> NodeView:
        with self._lock:
            return self.nodes.setdefault(node, NodeView(node))

    # ---- sending --------------------------------------------------------------------------------

    def send(self, name: str, node: int, **signals: Any) -> bool:
        """Encode and send once; False (and a reported fault) when the link is down. Never retried."""
        frame = encode(name, node, **signals)
        return self.send_frame(frame)

    def send_frame(self, frame: Frame) -> bool:
        with self._lock:
            transport = self._transport
        if transport is None:
            return False
        try:
            transport.send(frame)
            return True
        except TransportError as exc:
            self._link_failed(exc, transport)
            return False

    # ---- queries --------------------------------------------------------------------------------

    def link_up(self, node: int) -> bool:
        """Up only while STATUS frames arrive and the transport has no fault."""
        v = self.view(node)
        return self.fault is None and v.status_time >= 0 and time.monotonic() - v.status_time <= self.stale_after

    def wait_for(self, node: int, predicate: Callable[[NodeView], bool], timeout: float) -> bool:
        v = self.view(node)
        deadline = time.monotonic() + timeout
        with v.changed:
            while not predicate(v):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                v.changed.wait(left)
        return True

    def _ask(
        self, node: int, name: str, answered: Callable[[NodeView], bool], timeout: float, again: bool, **signals
    ) -> bool:
        """Send a request and wait for its answer; `again` asks again every REQUEST_RETRY_S within `timeout`.

        A query lost on the line (the first bytes after a UART opens, a CAN frame lost to a bus error) would
        otherwise cost the whole timeout, or the handshake. A PARAM write is sent once: PARAM_RESP does not say
        which request it answers, so a late second answer to a repeated write A could pass for a later write B's.
        """
        deadline = time.monotonic() + timeout
        while True:
            self.send(name, node, **signals)
            every = REQUEST_RETRY_S if again else timeout
            if self.wait_for(node, answered, max(0.0, min(every, deadline - time.monotonic()))):
                return True
            if time.monotonic() >= deadline:
                return False

    def handshake(self, node: int, timeout: float = 1.0) -> dict[str, Any]:
        """Ask for FW_VERSION; refuse (HandshakeError) on silence or a protocol major/hash mismatch."""
        v = self.view(node)
        with v.changed:
            v.version = None
        if not self._ask(node, "FW_VERSION_REQ", lambda n: n.version is not None, timeout, True):
            with self._lock:
                others = sorted(n for n, w in self.nodes.items() if n != node and w.frames)
            heard = ""
            if len(others) == 1:
                heard = f"; node {others[0]} answers on it: is that the robot?"
            elif others:
                heard = f"; nodes {', '.join(map(str, others))} answer on it: is one of them the robot?"
            raise HandshakeError(
                f"{self.url} node {node}: no FW_VERSION within {timeout:.1f} s{heard}; check the transport, the node"
                " number and power (or flash firmware with `fwbridge flash`)"
            )
        ver = dict(v.version or {})
        check_version(ver, f"{self.url} node {node}")
        return ver

    def read_param(self, node: int, name: str, timeout: float = 0.5) -> float:
        return self._param(node, name, None, timeout)

    def write_param(self, node: int, name: str, value: float, timeout: float = 0.5) -> float:
        return self._param(node, name, value, timeout)

    def _param(self, node: int, name: str, value: float | None, timeout: float) -> float:
        spec = param(name)
        if value is not None and not abs(value) <= FLOAT32_MAX:  # NaN too: PARAM_REQ carries a float32
            raise ValueError(
                f"{name}={value}: expected a finite number, {spec.minimum:g}..{spec.maximum:g} {spec.unit} on this node"
            )
        v = self.view(node)
        with v.changed:
            v.params.pop(spec.id, None)
        op = choice("PARAM_REQ", "Op", "READ" if value is None else "WRITE")
        signals = {"Op": op, "ParamId": spec.id, "Value": 0.0 if value is None else float(value)}
        asked = f"read of {name}" if value is None else f"write of {name}={value}"
        accepted: list[dict[str, Any]] = []  # the answer judged, not one a later frame puts in its place

        def answered(n: NodeView) -> bool:
            resp = n.params.get(spec.id)
            if resp is None or not answers(spec, value, resp):
                return False
            accepted.append(resp)
            return True

        if not self._ask(node, "PARAM_REQ", answered, timeout, value is None, **signals):
            heard = v.params.get(spec.id)
            if heard is None:
                raise TimeoutError(
                    f"{self.url} node {node}: no PARAM_RESP for {name} within {timeout} s; expected one answer per"
                    " PARAM_REQ. Check the node number and that the firmware runs (`fwbridge monitor`)"
                )
            raise TimeoutError(
                f"{self.url} node {node}: no PARAM_RESP within {timeout} s answers this {asked}; the one"
                f" heard ({label('PARAM_RESP', 'Result', heard['Result'])}, {name}={heard['Value']:g}) is not one it"
                " draws (docs/protocol.md, Parameters), so it answers an earlier request that timed out (PARAM_RESP"
                " does not say which it answers). The node may not have had this request: read the parameter again"
                " (`fwbridge info`)"
            )
        resp = accepted[-1]
        if resp["Result"] == RESULT["UNKNOWN_PARAM"]:  # a range would mislead: the firmware has no such parameter
            raise ValueError(
                f"node {node} refused the {asked}: UNKNOWN_PARAM (its firmware has no parameter {spec.id}; expected"
                " firmware of this protocol, see `fwbridge info`)"
            )
        if resp["Result"] != RESULT["OK"]:  # OUT_OF_RANGE, which only a write draws (answers)
            raise ValueError(
                f"node {node} refused the {asked}: {label('PARAM_RESP', 'Result', resp['Result'])}"
                f" (expected {spec.minimum:g}..{spec.maximum:g} {spec.unit})"
            )
        return float(resp["Value"])

    # ---- threads --------------------------------------------------------------------------------

    def _read_loop(self) -> None:
        while not self._halt.is_set():
            with self._lock:
                transport = self._transport
            if transport is None:
                self._reconnect()
                continue
            try:
                frame = transport.recv(0.05)
            except Exception as exc:  # TransportError, or a driver's own: either way the link has failed
                self._link_failed(exc, transport)
                continue
            if frame is None:
                continue
            try:
                d = decode(frame)
            except ProtocolError:
                self.decode_errors += 1
                continue
            if d.node:
                try:
                    self.view(d.node).on(d, time.monotonic())
                except Exception as exc:  # a listener's bug must not end the thread and leave the link looking up
                    self._link_failed(exc, transport)

    def _heartbeat_loop(self) -> None:
        counter = 0
        while not self._halt.wait(HEARTBEAT_PERIOD_S):
            self.send("HEARTBEAT", 0, Counter=counter, ProtoMajor=PROTO_MAJOR)
            counter = (counter + 1) & 0xFF

    def _link_failed(self, exc: BaseException, failed: Transport) -> None:
        """Report the fault, make one best-effort broadcast ESTOP (LINK_LOST), then close the failed transport;
        a late error from one already replaced is not this link's any more."""
        with self._lock:
            if self._transport is not failed:
                return
            transport, self._transport = failed, None
            self.bus_errors += 1
            self.fault = self.last_fault = f"link error on {self.url}: {exc}"
        log.warning("%s", self.fault)
        try:
            transport.send(encode("ESTOP", 0, Reason=choice("ESTOP", "Reason", "LINK_LOST")))
        except TransportError as again:
            log.warning("ESTOP (LINK_LOST) on %s not sent: %s; the firmware watchdog stops the wheels", self.url, again)
        transport.close()

    def _reconnect(self) -> None:
        if self._halt.wait(RECONNECT_PERIOD_S):
            return
        try:
            transport = self._opener(self.url)
        except TransportError as exc:
            said = f"reconnect to {self.url} failed: {exc}"
            if said != self._reconnect_failure:  # once per reason, not every period: 35 lines in 7 s hid the fault
                log.warning("%s; trying again every %g s", said, RECONNECT_PERIOD_S)
            self._reconnect_failure = said
            return
        with self._lock:
            if self._halt.is_set():  # close() ran while the port was opening
                transport.close()
                return
            self._transport = transport
            self.reconnects += 1
        if self._reconnect_failure is not None:
            log.warning("reconnected to %s", self.url)
            self._reconnect_failure = None
        for node in list(self.nodes):
            self.send("CONTROL", node, Action=choice("CONTROL", "Action", "DISARM"))
        with self._lock:
            if self._transport is transport:
                self.fault = None

    def close(self) -> None:
        self._halt.set()
        for t in (self._reader, self._heart):
            if t.is_alive():
                t.join()  # a reopen in progress ends once its opener returns
        with self._lock:
            transport, self._transport = self._transport, None
        if transport is not None:
            transport.close()


def answers(spec: ParamSpec, value: float | None, resp: dict[str, Any]) -> bool:
    """Whether a PARAM_RESP is one a node answers this read (value None) or write with (protocol.md, Parameters): it
    does not say which request it answers, and a late answer to one that timed out passed for the next one's."""
    result = int(resp["Result"])
    if result == RESULT["UNKNOWN_PARAM"]:  # true of the parameter, whatever was asked
        return True
    if value is None:
        return result == RESULT["OK"]
    sent = np.float32(value)  # what PARAM_REQ carries, and what the node takes
    if result == RESULT["OK"]:
        return np.float32(resp["Value"]) == sent
    return result == RESULT["OUT_OF_RANGE"] and not spec.accepts(float(sent))


def check_version(ver: dict[str, Any], who: str) -> None:
    """Refuse a node whose protocol major version or hash differs from the host's."""
    major, phash = int(ver["ProtoMajor"]), int(ver["ProtoHash"])
    if major != PROTO_MAJOR or phash != PROTOCOL_HASH:
        raise HandshakeError(
            f"{who}: firmware speaks protocol {major}.{int(ver['ProtoMinor'])} hash 0x{phash:06X}, the host"
            f" {PROTO_MAJOR}.x hash 0x{PROTOCOL_HASH:06X}; refusing to drive. Flash firmware built from this"
            " wheel.dbc (fwbridge flash) or install the host version that matches the firmware"
        )
