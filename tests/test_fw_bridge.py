"""Host side: odometry, BridgeRobot over an emulated node, safety behaviour, bus errors, the bridge backend."""

from __future__ import annotations

import math
import queue
import re
import struct
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np
import pytest
from fw_helpers import Spy, bus_name, emulated_bus, emulated_watchdog_s, until

from csmc.kinematics import MecanumGeometry
from csmc.types import Pose2D, Twist2D
from firmware_bridge import host
from firmware_bridge.bridge_robot import BridgeRobot
from firmware_bridge.emulator.device import Device
from firmware_bridge.host import HandshakeError, HostLink, NodeView, answers
from firmware_bridge.odometry import Odometry
from firmware_bridge.protocol import PROTO_MAJOR, PROTOCOL_HASH, Frame, choice, decode, encode, wrap_i16
from firmware_bridge.protocol.params import COUNTS_PER_TURN, param
from firmware_bridge.robots_file import RobotsFileError, parse_robots
from firmware_bridge.transport import Transport, TransportError, open_transport, parse_url
from firmware_bridge.transport.can_bus import CanTransport

GEOM = MecanumGeometry()
pytestmark = pytest.mark.usefixtures("starved_host")


def robot(url: str, node: int = 1, link: HostLink | None = None) -> BridgeRobot:
    link = link or HostLink(url)
    return BridgeRobot(f"r{node}", link, node, GEOM, Pose2D(), 20.0)


def drive(r: BridgeRobot, twist: Twist2D, seconds: float, rate: float = 50.0) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        r.command(twist)
        time.sleep(1.0 / rate)


# ---- odometry ------------------------------------------------------------------------------------


def test_odometry_straight_line_and_tick_wraparound() -> None:
    odo = Odometry(GEOM, Pose2D(1.0, 2.0, math.pi / 2))
    ticks = 32000  # near the 16-bit wrap
    odo.update((ticks,) * 4, 0, 0.0)
    for k in range(1, 101):  # 1 wheel turn in 1 s on every wheel, crossing 32767 -> -32768
        t = ticks + k * COUNTS_PER_TURN // 100
        wrapped = ((t + 0x8000) & 0xFFFF) - 0x8000
        assert odo.update((wrapped,) * 4, k * 10, 0.0)
    dist = 2 * math.pi * GEOM.wheel_radius
    assert odo.fused.x == pytest.approx(1.0, abs=1e-6)
    assert odo.fused.y == pytest.approx(2.0 + dist, rel=1e-3)
    assert odo.twist.vx == pytest.approx(dist, abs=0.02)  # last 10 ms: 13 or 14 counts
    assert not odo.update((wrapped,) * 4, 1000, 0.0), "a repeated uptime is not a new sample"


def test_odometry_starts_afresh_after_a_reboot_a_long_gap_or_a_bad_gyro() -> None:
    """A reboot (uptime back to 0) used to freeze odometry for an hour; one gyro sample stood for a 5 s gap."""
    per_10ms = COUNTS_PER_TURN // 100
    odo = Odometry(GEOM, Pose2D())
    t, k = 3_600_000, 0
    odo.update((k,) * 4, t, 0.0)

    def feed(samples: int, gyro: float = 0.0) -> int:
        nonlocal t, k
        accepted = 0
        for _ in range(samples):
            t, k = t + 10, k + per_10ms
            accepted += odo.update((wrap_i16(k),) * 4, t, gyro)
        return accepted

    assert feed(10) == 10
    x = odo.fused.x
    t, k = 0, 0  # the node rebooted: uptime and counters from zero
    odo.update((0,) * 4, t, 0.0)
    assert feed(10) == 10 and odo.fused.x > x + 0.02, "it drives on after the reboot's first sample"
    t += 5000  # five seconds without feedback, turning at 1 rad/s
    assert not odo.update((wrap_i16(k),) * 4, t, 1.0)
    assert odo.fused.theta == 0.0, "no heading jump from one gyro sample across the gap"
    assert not odo.update((wrap_i16(k + per_10ms),) * 4, t + 10, math.nan) and math.isfinite(odo.fused.theta)
    assert odo.gaps == 3


def test_odometry_trusts_the_gyro_for_yaw() -> None:
    odo = Odometry(GEOM, Pose2D(), gyro_weight=0.98)
    odo.update((0, 0, 0, 0), 0, 0.0)
    for k in range(1, 101):  # wheels say 0 rotation (slipping), gyro says 1 rad/s
        odo.update((0, 0, 0, 0), k * 10, 1.0)
    assert odo.fused.theta == pytest.approx(0.98, rel=1e-3)
    assert odo.encoders.theta == pytest.approx(0.0)
    assert odo.twist.omega == pytest.approx(0.98) and odo.encoder_twist.omega == 0.0  # each twist its own pose's


RAD_PER_COUNT = 2 * math.pi / COUNTS_PER_TURN
START_TICKS = (1234, -20000, 31000, -7)  # unequal, so a mix-up of wheels or of new and old counts shows


def _feed(odo: Odometry, per_step: tuple[int, int, int, int], steps: int, gyro: float, dt_ms: int = 10) -> None:
    """From START_TICKS at uptime 0, `per_step` counts on each wheel every dt_ms, the 16-bit counters wrapping."""
    odo.update(START_TICKS, 0, gyro)
    for k in range(1, steps + 1):
        ticks = tuple(wrap_i16(s + k * n) for s, n in zip(START_TICKS, per_step, strict=True))
        assert odo.update(ticks, k * dt_ms, gyro)


def test_odometry_strafe_moves_sideways_only() -> None:
    """A pure +vy twist turns the wheels (-, +, +, -) by the IK: y and vy change, x and the heading do not."""
    n = 10
    fl, fr, rl, rr = GEOM.inverse(Twist2D(0.0, 1.0, 0.0))
    assert (fl, rr) == (-fr, -rl) and fr == rl > 0
    odo = Odometry(GEOM, Pose2D(1.0, 2.0, 0.0))
    _feed(odo, (-n, n, n, -n), 50, 0.0)
    vy = GEOM.wheel_radius * n * RAD_PER_COUNT / 0.01  # 0.2 m/s
    for pose, twist in ((odo.fused, odo.twist), (odo.encoders, odo.encoder_twist)):
        assert pose.y == pytest.approx(2.0 + vy * 0.5, rel=1e-9)
        assert pose.x == pytest.approx(1.0, abs=1e-12) and pose.theta == pytest.approx(0.0, abs=1e-12)
        assert twist.vy == pytest.approx(vy, rel=1e-9)
        assert twist.vx == pytest.approx(0.0, abs=1e-12) and twist.omega == pytest.approx(0.0, abs=1e-12)


def test_odometry_rotation_in_place() -> None:
    """Wheels (-, +, -, +) turn the robot on the spot; the gyro agrees, so fused and encoder yaw are the same."""
    n = 10
    fl, fr, rl, rr = GEOM.inverse(Twist2D(0.0, 0.0, 1.0))
    assert (fl, rl) == (-fr, -rr) and fr == rr > 0
    omega = GEOM.wheel_radius * n * RAD_PER_COUNT / GEOM.k / 0.01  # about 0.95 rad/s
    odo = Odometry(GEOM, Pose2D(1.0, 2.0, 0.5), gyro_weight=0.5)
    _feed(odo, (-n, n, -n, n), 100, omega)
    assert odo.encoder_twist.omega == pytest.approx(omega, rel=1e-9)
    assert odo.twist.omega == pytest.approx(omega, rel=1e-9)
    for pose in (odo.encoders, odo.fused):
        assert pose.theta == pytest.approx(0.5 + omega, rel=1e-9)
        assert (pose.x, pose.y) == pytest.approx((1.0, 2.0), abs=1e-12)
    assert odo.twist.vx == pytest.approx(0.0, abs=1e-12) and odo.twist.vy == pytest.approx(0.0, abs=1e-12)


def test_gyro_weight_zero_and_one_are_the_two_ends_of_the_blend() -> None:
    n, gyro = 10, 0.3  # the gyro disagrees with the wheels' ~0.95 rad/s
    omega = GEOM.wheel_radius * n * RAD_PER_COUNT / GEOM.k / 0.01
    wheels_only, gyro_only = Odometry(GEOM, Pose2D(), gyro_weight=0.0), Odometry(GEOM, Pose2D(), gyro_weight=1.0)
    for odo in (wheels_only, gyro_only):
        _feed(odo, (-n, n, -n, n), 100, gyro)
        assert odo.encoders.theta == pytest.approx(omega, rel=1e-9)
    assert wheels_only.fused.theta == pytest.approx(omega, rel=1e-9)
    assert gyro_only.fused.theta == pytest.approx(gyro, rel=1e-9)
    for bad in (-0.01, 1.01, math.nan):
        with pytest.raises(ValueError, match="gyro_weight"):
            Odometry(GEOM, Pose2D(), gyro_weight=bad)


def test_a_gap_of_exactly_max_gap_ms_is_integrated() -> None:
    from firmware_bridge.odometry import MAX_GAP_MS

    per_gap = COUNTS_PER_TURN // 10
    odo = Odometry(GEOM, Pose2D())
    odo.update((0,) * 4, 0, 0.0)
    assert odo.update((per_gap,) * 4, MAX_GAP_MS, 0.0), "exactly MAX_GAP_MS is a sample, not a gap"
    assert odo.gaps == 0 and odo.fused.x == pytest.approx(GEOM.wheel_radius * math.tau / 10, rel=1e-9)
    x = odo.fused.x
    assert not odo.update((2 * per_gap,) * 4, 2 * MAX_GAP_MS + 1, 0.0), "one ms more is a gap"
    assert odo.gaps == 1 and odo.fused.x == x


def test_uptime_differences_wrap_at_32_bits_and_a_65_s_silence_is_a_gap() -> None:
    """STATUS.Uptime is a 32-bit ms counter: 2**32 - 5 -> 5 is a 10 ms step, but 65.546 s (2**16 + 10 ms) is a gap."""
    odo = Odometry(GEOM, Pose2D())
    odo.update((0,) * 4, 2**32 - 5, 0.0)
    assert odo.update((13,) * 4, 5, 0.0), "the counter wrapped: a 10 ms sample"
    assert odo.twist.vx == pytest.approx(GEOM.wheel_radius * 13 * RAD_PER_COUNT / 0.01, rel=1e-9)
    x = odo.fused.x
    assert not odo.update((26,) * 4, 5 + (1 << 16) + 10, 0.0), "not a 10 ms sample: 65.546 s passed"
    assert odo.gaps == 1 and odo.fused.x == x


def test_headings_stay_in_minus_pi_to_pi_after_turning_more_than_half_a_turn() -> None:
    """About 4 rad turned on the spot: fused and encoder headings are that angle wrapped into (-pi, pi]."""
    n, steps = 10, 420
    omega = GEOM.wheel_radius * n * RAD_PER_COUNT / GEOM.k / 0.01
    odo = Odometry(GEOM, Pose2D(), gyro_weight=0.5)
    _feed(odo, (-n, n, -n, n), steps, omega)
    turned = omega * steps * 0.01
    assert turned > 3.5
    for pose in (odo.fused, odo.encoders):
        assert -math.pi < pose.theta <= math.pi
        assert pose.theta == pytest.approx(turned - math.tau, rel=1e-9)


# ---- robot over an emulated node -------------------------------------------------------------------


def test_robot_drives_forward_and_reports_odometry() -> None:
    with emulated_bus((1,)) as (url, emu):
        r = robot(url)
        r.connect()
        assert r.version["FwMajor"] == 1 and r.read().fault is None
        drive(r, Twist2D(0.3, 0.0, 0.0), 1.0)
        moving = r.read()
        r.stop()
        fw = emu.devices[0].firmware
        # compared at rest: a starved host reads the feedback late, and the pose it has then is an older truth's
        until(lambda: max(map(abs, fw.wheel_speeds)) < 1e-3 and abs(r.read().twist.vx) < 1e-3, within=3.0)
        s = r.read()
        r.link.close()
        truth = fw.plant.pose
    assert 0.1 < s.pose.x < 0.4 and abs(s.pose.y) < 0.01
    assert s.pose.x == pytest.approx(truth[0], abs=0.02)
    assert moving.twist.vx == pytest.approx(0.3, abs=0.03)
    assert s.odometry is not None and s.odometry.x == pytest.approx(s.pose.x, abs=0.01)
    assert moving.odometry_twist is not None and moving.odometry_twist.vx == pytest.approx(0.3, abs=0.03)


def test_link_counts_as_up_only_while_status_arrives() -> None:
    with emulated_bus((1,)) as (url, emu):
        r = robot(url)
        r.connect()
        assert r.read().fault is None
        emu.stop()
        time.sleep(2 * host.STALE_AFTER_S)
        fault = r.read().fault
        r.command(Twist2D(0.1, 0, 0))
        r.link.close()
    assert fault is not None and fault.startswith(f"{r.name} (node 1, {url}): link stale: no STATUS from node 1")
    assert r.commands_dropped == 1, "no setpoint goes out on a stale link"


def _latched_then_cleared(r: BridgeRobot) -> tuple[str | None, int, bool, str | None]:
    """With the link up again: the fault read, the commands dropped, then after clear_fault() armed and the fault."""
    fault = r.read().fault
    r.command(Twist2D(0.2, 0, 0))
    dropped = r.commands_dropped
    r.clear_fault()
    armed = r.link.wait_for(r.node, lambda v: v.status["State"] == choice("STATUS", "State", "ARMED"), 1.0)
    return fault, dropped, armed, r.read().fault


def test_a_stale_link_stops_the_robot_and_stays_faulted_until_cleared() -> None:
    """STATUS lost one way: the host stops the node at once (its watchdog would allow 2 s) and latches."""
    with emulated_bus((1,)) as (url, emu):
        fw = emu.devices[0].firmware
        fw.params["WATCHDOG_MS"] = 2000
        spy = Spy(url)
        r = robot(url)
        r.connect()
        drive(r, Twist2D(0.2, 0, 0), 0.2)
        spy.drain()
        feedback, version = fw._feedback, fw._next_version
        fw._feedback = lambda t: []  # the node still hears the host; the host hears nothing
        fw._next_version = math.inf
        time.sleep(1.5 * host.STALE_AFTER_S)
        fault = r.read().fault
        until(lambda: fw.state == choice("STATUS", "State", "IDLE"), within=1.0)  # the stop, not the watchdog
        sent = [d for d in spy.drain() if d.node == 1]
        state_after_stop = fw.state
        fw._feedback, fw._next_version = feedback, version
        assert r.link.wait_for(1, lambda v: r.link.link_up(1), 1.0)
        still, dropped, armed, cleared = _latched_then_cleared(r)
        r.stop()
        r.link.close()
        spy.close()
    assert fault is not None and "): link stale" in fault
    assert [d.name for d in sent] == ["WHEEL_CMD", "CONTROL"]
    assert [sent[0].signals[k] for k in ("WheelFL", "WheelFR", "WheelRL", "WheelRR")] == [0, 0, 0, 0]
    assert sent[1].signals["Action"] == choice("CONTROL", "Action", "DISARM")
    assert state_after_stop == choice("STATUS", "State", "IDLE"), "disarmed long before its 2 s watchdog"
    assert still == fault and dropped == 1, "STATUS back is not enough: the fault stays latched"
    assert armed and cleared is None


@pytest.mark.parametrize("limit", [100.0, 81.92, 0.0, -1.0, math.nan])
def test_a_wheel_limit_no_wheel_cmd_can_carry_is_refused(limit) -> None:
    link = HostLink(f"can:virtual:{bus_name('limit')}")
    try:
        with pytest.raises(ValueError, match=r"max_wheel_speed .* expected more than 0 and at most 81.91 rad/s"):
            BridgeRobot("r1", link, 1, GEOM, Pose2D(), limit)
    finally:
        link.close()


def test_wheel_setpoints_beyond_the_limit_are_clamped_and_non_finite_ones_refused() -> None:
    """A controller never sends an out-of-limit or NaN command: command_wheels clamps to max_wheel_speed (20 here),
    and a NaN (which min/max would pass on as a full-speed wheel) is refused with nothing sent."""
    with emulated_bus((1,)) as (url, _):
        r = robot(url)
        r.connect()
        spy = Spy(url)
        r.command_wheels((100.0, -100.0, 3.0, 0.0))
        for bad in ((math.nan, 0.0, 0.0, 0.0), (0.0, 0.0, -math.inf, 0.0), (1.0, 2.0, 3.0)):
            with pytest.raises(ValueError, match="expected 4 finite wheel speeds"):
                r.command_wheels(bad)
        time.sleep(0.05)
        sent = [d for d in spy.drain() if d.name == "WHEEL_CMD"]
        r.stop()
        r.link.close()
        spy.close()
    assert [[d.signals[k] for k in ("WheelFL", "WheelFR", "WheelRL", "WheelRR")] for d in sent] == [[20, -20, 3, 0]]


def test_stop_says_it_failed_when_the_zero_setpoints_did_not_go_out() -> None:
    """stop() reports whether both the zeros and DISARM went out: a DISARM alone leaves the wheels on their last
    setpoint until the firmware ramps them, so `fwbridge drive` must not say the stop was sent."""
    with emulated_bus((1,)) as (url, _):
        r = robot(url)
        r.connect()
        send = r.link.send
        r.link.send = lambda name, node, **signals: name != "WHEEL_CMD" and send(name, node, **signals)
        stopped = r.stop()
        r.link.send = send
        r.stop()
        r.link.close()
    assert stopped is False


def test_a_node_disarmed_or_e_stopped_behind_the_hosts_back_is_a_named_fault_and_gets_no_setpoint() -> None:
    """docs/bridge.md, Link health: a firmware fault or a node that is not armed is reported in RobotState.fault, and
    no setpoint is sent meanwhile (the node would only answer NOT_ARMED or FAULT_LATCHED)."""
    idle, estop = choice("STATUS", "State", "IDLE"), choice("STATUS", "State", "ESTOP")
    with emulated_bus((1,)) as (url, _):
        r = robot(url)
        r.connect()
        faults = []
        for name, signals, state in (("CONTROL", {"Action": choice("CONTROL", "Action", "DISARM")}, idle),
                                     ("ESTOP", {"Reason": 0}, estop)):  # fmt: skip
            r.link.send(name, 1, **signals)  # another host program on the bus
            assert r.link.wait_for(1, lambda v, state=state: v.status["State"] == state, 1.0)
            spy = Spy(url)
            r.command(Twist2D(0.1, 0, 0))
            time.sleep(0.05)
            faults.append((r.read().fault, [d.name for d in spy.drain() if d.name == "WHEEL_CMD"]))
            spy.close()
        r.link.close()
    assert faults[0][0].endswith("): node 1 not armed (state IDLE)") and faults[0][1] == []
    assert faults[1][0].endswith("): firmware fault ESTOP") and faults[1][1] == []


def test_a_non_finite_twist_is_refused_and_nothing_is_sent() -> None:
    """A controller never sends a NaN: command() refuses a twist with NaN or inf in it before any WHEEL_CMD."""
    with emulated_bus((1,)) as (url, _):
        r = robot(url)
        r.connect()
        spy = Spy(url)
        for twist in (Twist2D(math.nan, 0, 0), Twist2D(0, math.inf, 0), Twist2D(0, 0, -math.inf)):
            with pytest.raises(ValueError, match="expected a finite twist"):
                r.command(twist)
        time.sleep(0.05)
        sent = [d.name for d in spy.drain() if d.name == "WHEEL_CMD"]
        r.stop()
        r.link.close()
        spy.close()
    assert sent == []


def test_connect_clears_a_timeout_an_earlier_session_left_latched() -> None:
    """docs/bridge.md, Connect: a TIMEOUT left latched is cleared (an e-stop never is), so the next run arms."""
    with emulated_bus((1,)) as (url, emu):
        fw = emu.devices[0].firmware
        fw.params["WATCHDOG_MS"] = 20
        link = HostLink(url)
        first = robot(url, link=link)
        first.connect()
        assert link.wait_for(1, lambda v: v.status["Faults"] & 1, 1.0), "no command: the watchdog latched TIMEOUT"
        fw.params["WATCHDOG_MS"] = 1000
        second = robot(url, link=link)
        second.connect()
        fault = second.read().fault
        second.stop()
        link.close()
    assert fault is None


def test_a_wheel_limit_beyond_the_firmwares_is_refused_before_arming() -> None:
    """The firmware would clamp each wheel alone beyond its MAX_WHEEL_SPEED, bending the twist."""
    with emulated_bus((1,)) as (url, emu):
        link = HostLink(url)
        r = BridgeRobot("r1", link, 1, GEOM, Pose2D(), 30.0)
        with pytest.raises(
            ValueError, match=r"max_wheel_speed 30.0 rad/s: expected at most node 1's MAX_WHEEL_SPEED, 25"
        ):
            r.connect()
        state = emu.devices[0].firmware.state
        emu.devices[0].firmware.params["MAX_WHEEL_SPEED"] = 20.3  # PARAM_RESP reads it back as 20.2999992
        same = BridgeRobot("r1", link, 1, GEOM, Pose2D(), 20.3)
        same.connect()  # equal at the wire's float32 precision: not refused
        same.stop()
        emu.devices[0].firmware.params["MAX_WHEEL_SPEED"] = 12.5
        own = BridgeRobot("r1", link, 1, GEOM, Pose2D())  # no limit given, as `fwbridge drive` makes it
        own.connect()
        own.stop()
        link.close()
    assert state == choice("STATUS", "State", "IDLE"), "refused before it was armed"
    assert own.max_wheel_speed == 12.5, "None takes the node's own MAX_WHEEL_SPEED"


def test_handshake_refuses_a_protocol_mismatch() -> None:
    from firmware_bridge.image import FLASH_BASE, build_image

    def flash_another_hash(devices: list[Device]) -> None:
        devices[0].flash.program_image(FLASH_BASE, build_image((9, 9, 9), proto_hash=0x00BEEF))
        devices[0].reset(time.monotonic())

    with emulated_bus((1,), prepare=flash_another_hash) as (url, emu):
        dev = emu.devices[0]
        r = robot(url)
        with pytest.raises(HandshakeError, match=r"hash 0x00BEEF.*refusing to drive"):
            r.connect()
        time.sleep(0.05)
        state = dev.firmware.state
        r.link.close()
    assert state == choice("STATUS", "State", "IDLE"), "a refused node is never armed"


def test_handshake_refuses_another_protocol_major_with_the_same_hash() -> None:
    def another_major(devices: list[Device]) -> None:
        devices[0].firmware.proto = (PROTO_MAJOR + 1, 0, PROTOCOL_HASH)  # only the major version differs

    with emulated_bus((1,), prepare=another_major) as (url, emu):
        fw = emu.devices[0].firmware
        r = robot(url)
        with pytest.raises(
            HandshakeError, match=rf"protocol {PROTO_MAJOR + 1}\.0 hash 0x{PROTOCOL_HASH:06X}.*refusing"
        ):
            r.connect()
        time.sleep(0.05)
        state = fw.state
        r.link.close()
    assert state == choice("STATUS", "State", "IDLE"), "a refused node is never armed"


def deaf_at_first(lost: dict[str, int]):
    """A device preparation: the node ignores the first lost[name] requests of each name, and sends no FW_VERSION
    of its own, so only answers to requests can end a handshake."""

    def prepare(devices: list[Device]) -> None:
        fw = devices[0].firmware
        fw._next_version = math.inf
        fw._boot_pending = False
        for name in lost:
            real = getattr(fw, f"_on_{name.lower()}")

            def once_deaf(frame: Frame, d, now: float, name=name, real=real) -> list[Frame]:
                if lost[name]:
                    lost[name] -= 1
                    return []
                return real(frame, d, now)

            setattr(fw, f"_on_{name.lower()}", once_deaf)

    return prepare


def test_handshake_and_param_reads_ask_again_when_a_request_is_lost() -> None:
    """A request lost on the line (a UART's first bytes after open) cost the whole timeout: the handshake failed
    unless the node's 1 Hz FW_VERSION happened to come within it."""
    lost = {"FW_VERSION_REQ": 1, "PARAM_REQ": 1}
    with emulated_bus((1,), prepare=deaf_at_first(lost)) as (url, _):
        spy = Spy(url)
        link = HostLink(url)
        try:
            version = link.handshake(1, timeout=1.0)
            cap = link.read_param(1, "MAX_WHEEL_SPEED", timeout=0.5)
            asked = [d.name for d in spy.drain() if d.name in lost]
            lost["PARAM_REQ"] = 1
            with pytest.raises(TimeoutError, match="no PARAM_RESP for WATCHDOG_MS"):
                link.write_param(1, "WATCHDOG_MS", 300.0, timeout=0.5)
            writes = [d for d in spy.drain() if d.name == "PARAM_REQ"]
        finally:
            link.close()
            spy.close()
    assert version["ProtoMajor"] == PROTO_MAJOR and cap > 0
    assert asked == ["FW_VERSION_REQ", "FW_VERSION_REQ", "PARAM_REQ", "PARAM_REQ"], asked
    assert len(writes) == 1, "a write is sent once: a late answer to a second could pass for a later write's"


def answers_late(delay: float, lose_second: bool):
    """A device preparation: the node answers each PARAM_REQ `delay` s late (a backlogged link), and the second
    request is lost when `lose_second`."""

    def prepare(devices: list[Device]) -> None:
        fw = devices[0].firmware
        real_param, real_advance = fw._on_param_req, fw.advance
        due: list[tuple[float, list[Frame]]] = []
        asked = []

        def param_req(frame: Frame, d, now: float) -> list[Frame]:
            asked.append(frame)
            if not (lose_second and len(asked) == 2):
                due.append((now + delay, real_param(frame, d, now)))
            return []

        def advance(now: float) -> list[Frame]:
            out = real_advance(now)
            while due and due[0][0] <= now:
                out += due.pop(0)[1]
            return out

        fw._on_param_req, fw.advance = param_req, advance

    return prepare


@pytest.mark.parametrize("first", [None, 5000.0], ids=["read", "refused-write"])
@pytest.mark.parametrize("lost", [True, False], ids=["write-lost", "write-answered"])
def test_a_late_answer_to_a_request_that_timed_out_does_not_pass_for_the_next_writes(first, lost) -> None:
    """PARAM_RESP does not say which request it answers: a late one to a read (OK, the old value) reported a write the
    node never got as done, and a late refusal refused a write of a value in range."""
    with emulated_bus((1,), prepare=answers_late(0.3, lost)) as (url, emu):
        link = HostLink(url)
        try:
            with pytest.raises(TimeoutError, match="no PARAM_RESP for RAMP_MS within 0.2 s"):
                link.read_param(1, "RAMP_MS", 0.2) if first is None else link.write_param(1, "RAMP_MS", first, 0.2)
            if lost:  # the late answer comes 0.1 s into this write's wait, the write's own never
                heard = "OK" if first is None else "OUT_OF_RANGE"
                with pytest.raises(
                    TimeoutError, match=rf"answers this write of RAMP_MS=50.0; the one heard \({heard},"
                ):
                    link.write_param(1, "RAMP_MS", 50.0, 1.0)
            else:
                assert link.write_param(1, "RAMP_MS", 50.0, 1.0) == 50.0
                assert link.write_param(1, "PID_KD", 0.1, 1.0) == np.float32(0.1), "0.1 as a float32 is 0.1's answer"
            in_force = emu.devices[0].firmware.params["RAMP_MS"]
        finally:
            link.close()
    assert in_force == (30.0 if lost else 50.0)


def test_connect_gives_the_parameter_read_its_whole_timeout() -> None:
    """prepare() read MAX_WHEEL_SPEED with read_param's own 0.5 s, whatever timeout connect() was given, so three
    PARAM_REQs lost on a busy bus failed a connect that had 2 s."""
    with emulated_bus((1,), prepare=deaf_at_first({"PARAM_REQ": 3})) as (url, _):
        r = robot(url)
        try:
            r.connect(timeout=2.0)
            assert r.read().fault is None
        finally:
            r.stop()
            r.link.close()


@pytest.mark.parametrize(
    ("nodes", "heard"),
    [((1,), "node 1 answers on it: is that the robot"), ((1, 2), "nodes 1, 2 answer on it: is one of them the robot")],
)
def test_handshake_times_out_on_a_silent_node_and_names_the_nodes_that_answer(nodes, heard) -> None:
    with emulated_bus(nodes) as (url, _):
        link = HostLink(url)
        assert all(link.wait_for(n, lambda v: v.frames > 0, 2.0) for n in nodes)
        with pytest.raises(HandshakeError, match=f"node 7: no FW_VERSION within 0.2 s; {heard}"):
            link.handshake(7, timeout=0.2)
        link.close()


class FailsAfterSending(Transport):
    """A transport whose send of the chosen WHEEL_CMD puts it on the wire and then reports an error.

    That is what an adapter does when it times out waiting for the ACK of a frame it did transmit: a host
    that retried would put the same Seq on the wire twice.
    """

    def __init__(self, url: str, fail_seq: int) -> None:
        self.inner = open_transport(url)
        self.url = self.inner.url
        self.fail_seq = fail_seq

    def send(self, frame: Frame) -> None:
        self.inner.send(frame)
        d = decode(frame)
        if d.name == "WHEEL_CMD" and d.signals["Seq"] == self.fail_seq:
            self.fail_seq = -1
            raise TransportError("send failed after transmission (injected)")

    def recv(self, timeout: float | None) -> Frame | None:
        return self.inner.recv(timeout)

    def close(self) -> None:
        self.inner.close()


def test_a_failed_send_is_not_retried_so_no_seq_reaches_the_wire_twice() -> None:
    with emulated_bus((1,)) as (url, emu):
        spy = Spy(url)
        r = robot(url, link=HostLink(url, opener=lambda u: FailsAfterSending(u, fail_seq=10)))
        r.connect()
        spy.drain()
        for _ in range(20):
            r.command(Twist2D(0.1, 0, 0))
            time.sleep(0.01)
        assert r.link.wait_for(1, lambda v: r.link.reconnects > 0, 2.0)
        time.sleep(0.1)
        r.clear_fault()
        time.sleep(0.1)
        for _ in range(10):
            r.command(Twist2D(0.1, 0, 0))
            time.sleep(0.01)
        sent = [d.signals["Seq"] for d in spy.drain() if d.name == "WHEEL_CMD" and d.node == 1]
        dropped = r.commands_dropped
        r.stop()
        r.link.close()
        spy.close()
    assert sent.count(10) == 1, f"the failed Seq 10 reached the wire {sent.count(10)} times"
    assert len(sent) == len(set(sent)) and sent == sorted(sent), f"duplicate or reordered Seq on the wire: {sent}"
    assert sent[:10] == list(range(1, 11)) and sent[10] > 10
    assert dropped >= 10, "setpoints during the fault are dropped, not queued for later"


class FailsOnDemand(Transport):
    """A transport whose next send raises once `fail` is set; the reopened one works."""

    fail = False

    def __init__(self, url: str, opened: list) -> None:
        self.inner = open_transport(url)
        self.url = self.inner.url
        self.closed = False
        opened.append(self)

    def send(self, frame: Frame) -> None:
        if FailsOnDemand.fail:
            FailsOnDemand.fail = False
            raise TransportError("adapter unplugged (injected)")
        self.inner.send(frame)

    def recv(self, timeout: float | None) -> Frame | None:
        return self.inner.recv(timeout)

    def close(self) -> None:
        self.closed = True
        self.inner.close()


def test_a_link_fault_stays_latched_though_the_link_is_back_before_the_robot_is_polled() -> None:
    with emulated_bus((1,)) as (url, emu):
        opened: list = []
        r = robot(url, link=HostLink(url, opener=lambda u: FailsOnDemand(u, opened)))
        r.connect()
        FailsOnDemand.fail = True
        r.link.send("HEARTBEAT", 0, Counter=0, ProtoMajor=PROTO_MAJOR)  # fails: the link reopens by itself
        assert r.link.wait_for(1, lambda v: r.link.reconnects > 0 and r.link.fault is None, 2.0)
        assert r.link.wait_for(1, lambda v: r.link.link_up(1), 1.0), "the link is up again"
        fault, dropped, armed, cleared = _latched_then_cleared(r)
        r.stop()
        r.link.close()
    assert fault is not None and "adapter unplugged" in fault
    assert dropped == 1, "no setpoint until the operator clears the fault"
    assert armed and cleared is None


def test_a_port_that_cannot_be_reopened_is_reported_once_per_reason_and_the_reconnect_once(caplog) -> None:
    """Logged every reopen period, a dead link printed 35 lines in 7 s, and the fault scrolled away."""
    import logging

    from firmware_bridge.host import RECONNECT_PERIOD_S

    with emulated_bus((1,)) as (url, emu):
        opened: list = []
        unplugged = threading.Event()
        reasons = iter(["no such device", "no such device", "no such device", "permission denied"])

        def opener(u: str):
            if unplugged.is_set():
                reason = next(reasons, None)
                if reason is not None:
                    raise TransportError(reason)
            return FailsOnDemand(u, opened)

        link = HostLink(url, opener=opener)
        with caplog.at_level(logging.WARNING, logger="firmware_bridge.host"):
            unplugged.set()
            FailsOnDemand.fail = True
            link.send("HEARTBEAT", 0, Counter=0, ProtoMajor=PROTO_MAJOR)
            assert link.wait_for(1, lambda v: link.reconnects > 0, 6 * RECONNECT_PERIOD_S + 2.0)
        link.close()
    said = [r.getMessage() for r in caplog.records if "reconnect" in r.getMessage()]
    assert [m.split(": ", 1)[1] for m in said[:-1]] == [
        "no such device; trying again every 0.2 s",
        "permission denied; trying again every 0.2 s",
    ], said
    assert said[-1] == f"reconnected to {url}"


def test_a_latched_e_stop_refuses_the_connect_with_a_command_that_pastes_into_a_shell() -> None:
    """The URL's `?` is a shell glob: unquoted, the suggested clear-faults command failed when pasted."""
    import shlex

    with emulated_bus((1,)) as (url, emu):
        spelled = f"{url}?receive_own_messages=false"
        r = robot(spelled)
        r.link.send("ESTOP", 1, Reason=choice("ESTOP", "Reason", "HOST_FAULT"))
        until(lambda: int(emu.devices[0].firmware.faults) & 2, within=2.0)
        assert r.link.wait_for(1, lambda v: v.status is not None and int(v.status["Faults"]) & 2, 2.0), "reported"
        try:
            with pytest.raises(RuntimeError, match="e-stop latched") as refused:
                r.connect()
        finally:
            r.link.close()
    command = str(refused.value).split("`")[1]
    assert shlex.split(command) == ["fwbridge", "drive", "--transport", spelled, "--node", "1", "--clear-faults"]
    assert f"--transport '{spelled}' " in command, "quoted: zsh refuses an unmatched glob, bash may match a file"


def test_a_late_error_from_a_replaced_port_does_not_close_the_new_one() -> None:
    with emulated_bus((1,)) as (url, emu):
        opened: list = []
        link = HostLink(url, opener=lambda u: FailsOnDemand(u, opened))
        FailsOnDemand.fail = True
        link.send("HEARTBEAT", 0, Counter=0, ProtoMajor=PROTO_MAJOR)
        assert link.wait_for(1, lambda v: link.reconnects > 0 and link.fault is None, 2.0)
        old, new = opened
        link._link_failed(TransportError("late error from the old port"), old)
        current, closed, fault, errors = link._transport, new.closed, link.fault, link.bus_errors
        link.close()
    assert current is new and not closed, "the reopened port is kept"
    assert fault is None and errors == 1, "only the first failure counts"


def test_a_listener_that_raises_fails_the_link_instead_of_ending_its_thread() -> None:
    with emulated_bus((1,)) as (url, emu):
        r = robot(url)
        r.connect()

        def broken(view) -> None:
            raise RuntimeError("a bug in a listener (injected)")

        r.link.view(1).listeners.append(broken)
        assert r.link.wait_for(1, lambda v: r.link.bus_errors > 0, 1.0)
        r.link.view(1).listeners.remove(broken)
        fault = r.read().fault
        alive = r.link._reader.is_alive()
        assert r.link.wait_for(1, lambda v: r.link.link_up(1), 2.0), "it reconnected and hears the node again"
        r.link.close()
    assert alive and fault is not None and "a bug in a listener" in fault


def test_close_during_a_reconnect_closes_the_port_the_reconnect_opens() -> None:
    with emulated_bus((1,)) as (url, emu):
        opened: list = []

        def slow(u: str) -> Transport:
            if opened:
                time.sleep(0.5)  # the reopen is still in progress when close() is called
            return FailsOnDemand(u, opened)

        link = HostLink(url, opener=slow)
        FailsOnDemand.fail = True
        link.send("HEARTBEAT", 0, Counter=0, ProtoMajor=PROTO_MAJOR)
        time.sleep(0.35)  # the reader waits RECONNECT_PERIOD_S (0.2 s), then starts the slow reopen
        link.close()
    assert len(opened) == 2 and all(t.closed for t in opened), "no port left open after close()"
    assert link._transport is None


def test_setpoints_are_never_retried_and_stop_goes_out_on_exit() -> None:
    with emulated_bus((1,)) as (url, emu):
        spy = Spy(url)
        r = robot(url)
        r.connect()
        spy.drain()
        for _ in range(25):
            r.command(Twist2D(0.1, 0, 0))
            time.sleep(0.01)
        r.stop()
        disarmed = until(lambda: emu.devices[0].firmware.state == choice("STATUS", "State", "IDLE"), within=2.0)
        sent = [d for d in spy.drain() if d.node == 1]
        r.link.close()
        spy.close()
    cmds = [d for d in sent if d.name == "WHEEL_CMD"]
    assert len(cmds) == 26 and len({c.signals["Seq"] for c in cmds}) == 26
    assert cmds[-1].signals["WheelFL"] == 0 and cmds[-1].signals["WheelRR"] == 0
    assert any(d.name == "CONTROL" and d.signals["Action"] == choice("CONTROL", "Action", "DISARM") for d in sent)
    assert disarmed


class FlakyBus(can.BusABC):
    """A virtual bus that reports BusState.ERROR or raises CanOperationError from the time it is told to."""

    def __init__(self, channel: str, mode: str) -> None:
        self._inner = can.Bus(interface="virtual", channel=channel)
        self.mode = mode
        self._fail_at = math.inf
        super().__init__(channel)

    def fail_after(self, seconds: float) -> None:
        self._fail_at = time.monotonic() + seconds

    def _failing(self) -> bool:
        return self.mode != "" and time.monotonic() > self._fail_at

    @property
    def state(self) -> can.BusState:
        return can.BusState.ERROR if self.mode == "state" and self._failing() else can.BusState.ACTIVE

    def _recv_internal(self, timeout):
        if self.mode == "raise" and self._failing():
            raise can.CanOperationError("bus-off (injected)")
        return self._inner.recv(timeout), False

    def send(self, msg, timeout=None) -> None:
        self._inner.send(msg, timeout)

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


@pytest.mark.parametrize("mode", ["raise", "state"])
def test_bus_error_stops_reports_and_reconnects(mode: str) -> None:
    with emulated_bus((1,)) as (url, emu):
        channel = url.split(":", 2)[2]
        opened: list[FlakyBus] = []

        def opener(u: str) -> CanTransport:
            bus = FlakyBus(channel, mode if not opened else "")  # the reopened bus is healthy
            opened.append(bus)
            return CanTransport(parse_url(u), bus=bus)

        spy = Spy(url)
        link = HostLink(url, opener=opener)
        r = robot(url, link=link)
        r.connect()
        opened[0].fail_after(0.15)  # while driving, however long a starved host took to connect
        drive(r, Twist2D(0.2, 0, 0), 0.5)
        until(lambda: link.reconnects > 0, within=2.0)
        time.sleep(0.3)
        fault = r.read().fault
        r.command(Twist2D(0.2, 0, 0))
        state_after = emu.devices[0].firmware.state
        on_wire = spy.drain()
        disarms = [d for d in on_wire if d.name == "CONTROL" and d.signals["Action"] == 3]
        estops = [d for d in on_wire if d.name == "ESTOP"]
        faults_after = emu.devices[0].firmware.faults
        wheels_after = emu.devices[0].firmware.wheel_speeds
        r.clear_fault()
        time.sleep(0.1)
        drive(r, Twist2D(0.2, 0, 0), 0.3)
        resumed = r.read()
        r.stop()
        link.close()
        spy.close()
    assert link.bus_errors >= 1 and link.reconnects == 1
    assert fault is not None and "link error" in fault, fault
    assert disarms, "after reconnecting the host sends DISARM (stop)"
    assert [(d.node, d.signals["Reason"]) for d in estops] == [(0, choice("ESTOP", "Reason", "LINK_LOST"))], (
        "one best-effort broadcast ESTOP (LINK_LOST) before the failed transport is closed"
    )
    assert faults_after & 2, "the node latched that e-stop"
    assert state_after != choice("STATUS", "State", "ARMED")
    assert max(abs(w) for w in wheels_after) < 0.5
    assert resumed.fault is None and resumed.twist.vx > 0.1, "the robot drives again only after clear_fault()"


# ---- HostLink on a scripted transport (no bus, no emulator) -------------------------------------


class ScriptedTransport(Transport):
    """A link with no bus: the test queues what nodes send, `reply` answers each frame the host sends, and
    `fail_send` / `fail_recv` (an exception) make send / recv raise."""

    def __init__(self, reply=lambda frame: []) -> None:
        self.inbox: queue.Queue[Frame] = queue.Queue()
        self.sent: list[Frame] = []
        self.reply = reply
        self.fail_send: Exception | None = None
        self.fail_recv: Exception | None = None
        self.closed = False

    def send(self, frame: Frame) -> None:
        if self.fail_send is not None:
            raise self.fail_send
        self.sent.append(frame)
        for answer in self.reply(frame):
            self.inbox.put(answer)

    def recv(self, timeout: float | None) -> Frame | None:
        if self.fail_recv is not None:
            raise self.fail_recv
        try:
            return self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self.closed = True


def scripted_link(transport: ScriptedTransport, heartbeat: bool = False, **kw) -> HostLink:
    """A HostLink on `transport` whose reopening fails, so a link fault stays until the test ends."""
    opened = iter([transport])

    def opener(url: str) -> Transport:
        t = next(opened, None)
        if t is None:
            raise TransportError("no such device (scripted)")
        return t

    return HostLink("scripted:test", opener=opener, heartbeat=heartbeat, **kw)


def status_frame(node: int, uptime: int = 0) -> Frame:
    """STATUS packed by hand (protocol.md): State ARMED (2) and HostSeen 1 in byte 0, Faults, LastSeq, Uptime."""
    return Frame(0x040 | node, struct.pack("<BHBI", 0x12, 0, 0, uptime))


def test_a_failed_link_is_down_names_the_error_and_sends_nothing_more() -> None:
    """A fresh STATUS does not make a failed link up, and nothing is reported sent until it is back."""
    t = ScriptedTransport()
    link = scripted_link(t, stale_after=10.0)
    try:
        t.inbox.put(status_frame(1))
        assert link.wait_for(1, lambda v: v.status is not None, 1.0) and link.link_up(1)
        t.fail_send = TransportError("adapter unplugged (scripted)")
        assert not link.send("HEARTBEAT", 0, Counter=0, ProtoMajor=PROTO_MAJOR)
        t.fail_send = None
        assert link.fault == "link error on scripted:test: adapter unplugged (scripted)" and t.closed
        assert not link.link_up(1), "down, though its last STATUS is 0 s old"
        assert not link.send("HEARTBEAT", 0, Counter=1, ProtoMajor=PROTO_MAJOR), "no transport: not sent"
        assert t.sent == []
    finally:
        link.close()


def test_an_exception_of_the_driver_in_recv_fails_the_link_with_a_link_lost_estop() -> None:
    """docs/bridge.md: a driver's own exception in the receive thread fails the link instead of ending the thread."""
    t = ScriptedTransport()
    t.fail_recv = OSError("driver bug (scripted)")
    link = scripted_link(t)
    try:
        assert until(lambda: t.closed, within=2.0), "the failed transport is closed"
        assert "driver bug (scripted)" in link.fault and link._reader.is_alive()
        link_lost = bytes([choice("ESTOP", "Reason", "LINK_LOST")])
        assert [(f.arbitration_id, f.data) for f in t.sent] == [(0x000, link_lost)], "broadcast ESTOP LINK_LOST"
    finally:
        link.close()


def test_a_status_exactly_stale_after_old_still_counts_and_one_a_hair_older_does_not(monkeypatch) -> None:
    """The link is up while the last STATUS is at most stale_after old (a frozen host clock, so exact)."""
    monkeypatch.setattr(host, "time", SimpleNamespace(monotonic=lambda: 100.0))
    link = scripted_link(ScriptedTransport(), stale_after=0.5)
    try:
        v = link.view(1)
        v.status_time = 99.5
        assert link.link_up(1)
        v.status_time = math.nextafter(99.5, 0.0)
        assert not link.link_up(1)
    finally:
        link.close()


def test_feedback_is_kept_in_wheel_order_and_handed_on_when_imu_ends_the_group() -> None:
    """Bring-up checklist: odometry runs when IMU arrives, with that group's STATUS and ticks; wheels FL FR RL RR."""
    v = NodeView(1)
    seen = []
    v.listeners.append(lambda view: seen.append((view.status["Uptime"], view.ticks, view.wheel_vel, view.imu["GyroZ"])))
    group = [
        status_frame(1, uptime=1000),
        Frame(0x051, struct.pack("<4h", 1, -2, 3, -4)),
        Frame(0x061, struct.pack("<4h", 150, -250, 350, -450)),  # 0.01 rad/s a count
    ]
    for f in group:
        v.on(decode(f), 0.0)
    assert seen == [], "no odometry before the group's IMU"
    v.on(decode(Frame(0x071, struct.pack("<4h", 700, 0, 0, 9810))), 0.0)  # GyroZ 0.7 rad/s
    [(uptime, ticks, vel, gyro)] = seen
    assert (uptime, ticks) == (1000, (1, -2, 3, -4))
    assert vel == pytest.approx((1.5, -2.5, 3.5, -4.5)) and gyro == pytest.approx(0.7)


def test_heartbeats_go_to_node_0_with_the_protocol_major_and_a_counter_wrapping_255_to_0(monkeypatch) -> None:
    """protocol.md: HEARTBEAT to node 0 (id 0x080), Counter 8 bits; a counter that did not wrap ended the thread."""
    monkeypatch.setattr(host, "HEARTBEAT_PERIOD_S", 0.0002)
    t = ScriptedTransport()
    link = scripted_link(t, heartbeat=True)
    try:
        assert until(lambda: len(t.sent) >= 260, within=10.0)
    finally:
        link.close()
    assert {f.arbitration_id for f in t.sent} == {0x080}
    assert [f.data for f in t.sent] == [bytes([k & 0xFF, PROTO_MAJOR]) for k in range(len(t.sent))]


def test_a_handshake_is_answered_only_by_a_fw_version_heard_after_it_asks() -> None:
    """The node answered once and then fell silent: the FW_VERSION heard before does not pass the next handshake."""
    asked = []
    version = Frame(0x0A1, bytes([PROTO_MAJOR, 0, 1, 0, 0]) + PROTOCOL_HASH.to_bytes(3, "little"))  # firmware 1.0.0

    def answer_once(frame: Frame) -> list[Frame]:
        asked.append(frame)
        return [version] if len(asked) == 1 else []

    link = scripted_link(ScriptedTransport(answer_once))
    try:
        assert link.handshake(1, timeout=0.3)["ProtoHash"] == PROTOCOL_HASH
        with pytest.raises(HandshakeError, match="node 1: no FW_VERSION within 0.3 s"):
            link.handshake(1, timeout=0.3)
    finally:
        link.close()


def test_which_param_resp_answers_a_request_is_protocol_mds_rule() -> None:
    """Parameters: an OK with another value, or a refusal of a value in range, answers an earlier request;
    UNKNOWN_PARAM is true of the parameter whatever was asked, and a read is answered by OK only."""
    ok, unknown, out = (choice("PARAM_RESP", "Result", r) for r in ("OK", "UNKNOWN_PARAM", "OUT_OF_RANGE"))
    ramp = param("RAMP_MS")  # 1..1000 ms

    def resp(result: int, value: float = 30.0) -> dict:
        return {"Result": result, "ParamId": ramp.id, "Value": value}

    assert answers(ramp, None, resp(ok)) and answers(ramp, None, resp(unknown))
    assert not answers(ramp, None, resp(out)), "a refusal answers a write, never a read"
    assert answers(ramp, 50.0, resp(ok, 50.0)) and answers(ramp, 50.0, resp(unknown))
    assert not answers(ramp, 50.0, resp(ok, 30.0)) and not answers(ramp, 50.0, resp(out))
    assert answers(ramp, 5000.0, resp(out)) and not answers(ramp, 5000.0, resp(ok, 30.0))
    assert answers(param("PID_KD"), 0.1, resp(ok, float(np.float32(0.1)))), "the float32 of the value sent"


def param_answer(result: str, value: float):
    """A scripted node's reply: every PARAM_REQ answered with this Result and Value, whatever it asked."""

    def reply(frame: Frame) -> list[Frame]:
        d = decode(frame)
        if d.name != "PARAM_REQ":
            return []
        code = choice("PARAM_RESP", "Result", result)
        return [encode("PARAM_RESP", 1, Result=code, ParamId=d.signals["ParamId"], Value=value)]

    return reply


def test_a_parameter_the_node_does_not_know_is_refused_not_returned() -> None:
    """PARAM_RESP UNKNOWN_PARAM (firmware without that parameter) is a refusal at once, for a read or a write."""
    link = scripted_link(ScriptedTransport(param_answer("UNKNOWN_PARAM", 0.0)))
    try:
        no_such = r": UNKNOWN_PARAM \(its firmware has no parameter \d+; expected firmware of this protocol"
        with pytest.raises(ValueError, match="node 1 refused the write of PID_KD=0.5" + no_such) as write:
            link.write_param(1, "PID_KD", 0.5, timeout=1.0)
        with pytest.raises(ValueError, match="node 1 refused the read of PID_KD" + no_such) as read:
            link.read_param(1, "PID_KD", timeout=1.0)
        assert "None" not in str(read.value) and ".." not in str(write.value)  # no value read, no range to keep
    finally:
        link.close()


def test_frames_that_claim_node_0_make_no_node() -> None:
    """Node 0 is the broadcast, host to nodes only (protocol.md): a STATUS with node 0 is nobody's."""
    t = ScriptedTransport()
    link = scripted_link(t)
    try:
        t.inbox.put(status_frame(0))
        t.inbox.put(status_frame(1))
        assert link.wait_for(1, lambda v: v.status is not None, 1.0)
        assert sorted(link.nodes) == [1]
    finally:
        link.close()


# ---- robots file ---------------------------------------------------------------------------------


def test_robots_file_validation_names_entry_and_key(tmp_path: Path) -> None:
    ok = parse_robots({"robots": [{"name": "a", "transport": "can:virtual:x", "node": 1, "start": [1, 2, 90]}]})
    assert ok.robots[0].start == Pose2D(1.0, 2.0, math.pi / 2)

    def one(**kw) -> dict:
        return {"robots": [{"name": "a", "transport": "can:virtual:x", "node": 1, **kw}]}

    twice = {"robots": one()["robots"] + [{"name": "b", "transport": "can:virtual:x", "node": 1}]}
    cases = [
        ({"robots": []}, "robots: expected a non-empty list"),
        (one(node=16), r"robots\[0\].node: expected an integer 1-15"),
        (one(transport="bogus"), r"robots\[0\].transport: .*expected can:INTERFACE"),
        (one(start=[1, 2]), r"start: expected \[x, y, yaw_deg\]"),
        (one(start=[1, 2, 3, 4]), r"start: expected \[x, y, yaw_deg\]"),
        (one(start=[math.nan, 0, 0]), r"robots\[0\].start: expected \[x, y, yaw_deg\]"),
        (one(start=[0, math.inf, 0]), r"robots\[0\].start: expected \[x, y, yaw_deg\]"),
        (one(node=0), r"robots\[0\].node: expected an integer 1-15, got 0"),
        (one(node=True), r"robots\[0\].node: expected an integer 1-15, got True"),
        (one(name=""), r"robots\[0\].name: expected a robot name, got ''"),
        ({"emulate": "yes", **one()}, r"emulate: expected true or false, got 'yes'"),
        ({"robot": one()["robots"]}, r"top level: unknown key\(s\) \['robot'\]; expected robots, emulate"),
        (one(speed=1), r"unknown key\(s\) \['speed'\]"),
        ({"emulate": True, **one(transport="can:socketcan:can0")}, r"robots\[0\].transport: emulate: true needs"),
        (twice, "appears twice"),
        (
            {"robots": one()["robots"] + [{"name": "a", "transport": "can:virtual:x", "node": 2}]},
            r"robots\[1\].name: 'a' appears twice; expected one name per robot",
        ),
        (
            {
                "robots": [
                    {"name": "a", "transport": "uart:/dev/ttyUSB0", "node": 1},
                    {"name": "b", "transport": "uart:/dev/ttyUSB0?baudrate=230400", "node": 2},
                ]
            },  # fmt: skip
            r"robots\[1\].transport: uart:/dev/ttyUSB0 is a's too; a UART reaches one robot",
        ),
        (
            {
                "robots": [
                    {"name": "a", "transport": "can:slcan:/dev/ttyACM0", "node": 1},
                    {"name": "b", "transport": "can:slcan:/dev/ttyACM0?sleep_after_open=0", "node": 2},
                ]
            },  # fmt: skip
            r"robots\[1\].transport: can:slcan:/dev/ttyACM0\?sleep_after_open=0 opens a's adapter "
            r"\(can:slcan:/dev/ttyACM0\) again; expected the same transport text",
        ),
        (
            {
                "robots": [
                    {"name": "a", "transport": "can:slcan:/dev/ttyACM0", "node": 1},
                    {"name": "b", "transport": "uart:/dev/ttyACM0", "node": 2},
                ]
            },  # fmt: skip
            r"robots\[1\].transport: uart:/dev/ttyACM0 is a's too",  # a CAN adapter's device
        ),
    ]
    tty = tmp_path / "ttyACM0"
    tty.touch()
    (tmp_path / "usb-CANable").symlink_to(tty)
    linked = [
        {"name": n, "transport": f"can:slcan:{tmp_path / d}", "node": 1}
        for n, d in (("a", "ttyACM0"), ("b", "usb-CANable"))
    ]
    with pytest.raises(RobotsFileError, match=r"robots\[1\].transport: .*usb-CANable opens a's adapter"):
        parse_robots({"robots": linked})  # /dev/serial/by-id links name the same tty
    shared = [{"name": n, "transport": "can:slcan:/dev/ttyACM0", "node": i} for i, n in enumerate("ab", 1)]
    assert len(parse_robots({"robots": shared}).robots) == 2, "robots on one bus, spelled alike, share its link"
    pty = [{"name": n, "transport": "uart:pty", "node": 1} for n in "ab"]
    assert len(parse_robots({"emulate": True, "robots": pty}).robots) == 2, "each emulated robot gets its own pty"
    for data, match in cases:
        with pytest.raises(RobotsFileError, match=match):
            parse_robots(data, "robots.yaml")


def test_a_missing_robots_file_is_refused_naming_it_with_an_example(tmp_path: Path) -> None:
    """A robots path that is no file says so and shows what one looks like, not the bare errno."""
    from firmware_bridge.robots_file import load_robots

    for path in (tmp_path / "nope.yaml", tmp_path):
        with pytest.raises(RobotsFileError, match=rf"(?s)^{re.escape(str(path))}: no such robots file.*robots:"):
            load_robots(path)


def test_a_robots_file_with_a_key_given_twice_is_refused_naming_the_file(tmp_path: Path) -> None:
    from firmware_bridge.robots_file import load_robots

    p = tmp_path / "robots.yaml"
    p.write_text("robots:\n  - {name: a, transport: 'can:virtual:x', node: 1, node: 2}\n")
    with pytest.raises(RobotsFileError, match=r"(?s)robots.yaml: not valid YAML.*found key 'node' again"):
        load_robots(p)


# ---- the backend under the csmc runner -------------------------------------------------------------


def _robots_yaml(tmp_path: Path, bus: str | None = None) -> Path:
    """Three emulated robots: two on one virtual CAN bus (`bus`, else a fresh one), one on a UART pty."""
    p = tmp_path / "robots.yaml"
    bus = bus or bus_name("run")
    p.write_text(
        "emulate: true\nrobots:\n"
        f"  - {{name: follower0, transport: 'can:virtual:{bus}', node: 1}}\n"
        f"  - {{name: follower1, transport: 'can:virtual:{bus}', node: 2}}\n"
        "  - {name: follower2, transport: 'uart:pty', node: 3}\n"
    )
    return p


def test_runner_drives_a_formation_of_emulated_robots(tmp_path: Path) -> None:
    from csmc.runner import run
    from csmc.scenario import load_scenario

    sc = load_scenario("open-field", duration=4)
    res = run(sc, "bridge", tmp_path / "run", backend_options={"robots": _robots_yaml(tmp_path)})
    poses = res.log.arrays()["poses"]
    assert poses.shape[1] == 3 and poses.shape[0] >= 150
    assert res.metrics.rmse_dist < 0.15, res.metrics.to_dict()
    assert all(poses[-1, i, 0] > poses[0, i, 0] + 0.3 for i in range(3)), "every robot moved with the leader"
    assert (tmp_path / "run" / "trajectory.csv").is_file()


def test_the_run_files_say_which_robot_faulted_when(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A lost link latches a fault and the run goes on; trajectory.csv and metrics.json keep when and what it was."""
    import csv
    import json

    from csmc.cli import _summary
    from csmc.runner import run
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import BridgeBackend
    from firmware_bridge.robots_file import load_robots

    sc = load_scenario("open-field", duration=3)
    backend = BridgeBackend(sc, load_robots(_robots_yaml(tmp_path)))
    lost = next(d.firmware for e in backend.emulators for d in e.devices if d.firmware.node == 2)
    real_feedback = lost._feedback

    def silenced(t: float, _: float) -> None:
        if t >= 1.0:
            lost._feedback = lambda _t: []  # node 2 (follower1) falls silent a second into the run
        else:
            lost._feedback = real_feedback

    result = run(sc, backend, tmp_path / "run", on_tick=silenced)
    _summary(result)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    rows = list(csv.DictReader((tmp_path / "run" / "trajectory.csv").open()))
    [episode] = [e for e in metrics["robot_faults"] if e["robot"] == 1]  # (others only if the host starves)
    assert 1.0 < episode["t"] < 3.0, episode  # stale STALE_AFTER_S of wall time after the silence, in tick time
    # named as the robots file names it: by index alone, robot 1 could not be told from node 1 (follower0)
    assert re.match(
        r"follower1 \(node 2, can:virtual:fwtest-run-\S+\): link stale: no STATUS from node 2", episode["fault"]
    ), episode
    assert metrics["robots"] == ["follower0", "follower1", "follower2"], "the index each row and fault numbers"
    flagged = [float(r["t"]) for r in rows if r["robot"] == "1" and r["robot_fault"] == "1"]
    assert flagged[0] == episode["t"], "metrics.json and trajectory.csv give the onset the same time"
    assert flagged[-1] == float(rows[-1]["t"]), "the fault stays latched to the end of the run"
    assert f"warning: robot 1 faulted at t = {episode['t']:.2f} s: {episode['fault']}\n" in capsys.readouterr().err


def test_the_robots_file_of_the_docs_runs_open_field_on_emulated_robots(tmp_path: Path) -> None:
    """docs/bridge.md's example, with each transport swapped for an emulated one: its start poses fit the formation."""
    import re

    import yaml

    from csmc.runner import run
    from csmc.scenario import load_scenario

    text = (Path(__file__).resolve().parents[1] / "docs" / "bridge.md").read_text()
    example = yaml.safe_load(re.search(r"Write a robots file:\n\n```yaml\n(.*?)```", text, re.S).group(1))
    bus = bus_name("docs")
    for r in example["robots"]:
        r["transport"] = f"can:virtual:{bus}" if r["transport"].startswith("can:") else "uart:pty"
    path = tmp_path / "robots.yaml"
    path.write_text(yaml.safe_dump({"emulate": True, **example}))
    res = run(load_scenario("open-field", duration=1), "bridge", tmp_path / "run", backend_options={"robots": path})
    first = res.log.arrays()["poses"][0, 0]
    assert first[:2] == pytest.approx(example["robots"][0]["start"][:2], abs=0.02)


def test_a_second_ctrl_c_while_closing_still_stops_every_other_robot(tmp_path: Path) -> None:
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import BridgeBackend
    from firmware_bridge.robots_file import load_robots

    backend = BridgeBackend(load_scenario("open-field"), load_robots(_robots_yaml(tmp_path)))
    first, *others = backend.robots
    stopped = []

    def interrupted() -> None:
        raise KeyboardInterrupt

    first.stop = interrupted
    for r in others:
        real = r.stop
        r.stop = lambda real=real, name=r.name: (stopped.append(name), real())[1]
    with pytest.raises(KeyboardInterrupt):
        backend.close()
    states = [d.firmware.state for e in backend.emulators for d in e.devices]
    assert stopped == [r.name for r in others], "the robots after the interrupted one were still stopped"
    assert all(not link._reader.is_alive() for link in backend.links.values()), "every link closed"
    assert len(states) == 3 and choice("STATUS", "State", "ARMED") not in states, "none left armed (ESTOP or IDLE)"


def test_a_silent_node_gets_the_exit_estop_though_its_last_status_said_idle(tmp_path: Path) -> None:
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import BridgeBackend
    from firmware_bridge.robots_file import load_robots

    bus = bus_name("silent")
    robots = _robots_yaml(tmp_path, bus)
    backend = BridgeBackend(load_scenario("open-field"), load_robots(robots))
    spy = Spy(f"can:virtual:{bus}")
    silent = backend.robots[0]
    silent.link.send("CONTROL", silent.node, Action=choice("CONTROL", "Action", "DISARM"))
    assert silent.link.wait_for(silent.node, lambda v: v.status["State"] == choice("STATUS", "State", "IDLE"), 1.0)
    fw = next(d.firmware for e in backend.emulators for d in e.devices if d.firmware.node == silent.node)
    fw._feedback = lambda t: []  # the node falls silent: its last STATUS said IDLE
    view = silent.link.view(silent.node)
    until(lambda: time.monotonic() - view.status_time > 0.1, within=2.0)  # no STATUS of before still queued
    spy.drain()
    backend.close()
    sent = [d for d in spy.drain() if d.name == "ESTOP"]
    spy.close()
    assert [(d.node, d.signals["Reason"]) for d in sent] == [(silent.node, choice("ESTOP", "Reason", "HOST_EXIT"))]


def test_ctrl_c_stops_every_robot(tmp_path: Path) -> None:
    from csmc.runner import run
    from csmc.scenario import load_scenario
    from firmware_bridge import backend as backend_mod

    seen = {}
    real_close = backend_mod.BridgeBackend.close

    def spy_close(self) -> None:
        real_close(self)
        seen["sent"] = [r.commands_sent for r in self.robots]
        seen["states"] = [d.firmware.state for e in self.emulators for d in e.devices]

    def interrupt(t: float, _: float) -> None:
        if t > 0.5:
            raise KeyboardInterrupt

    backend_mod.BridgeBackend.close = spy_close
    try:
        with pytest.raises(KeyboardInterrupt):
            run(load_scenario("open-field", duration=5), "bridge", None, on_tick=interrupt,
                backend_options={"robots": _robots_yaml(tmp_path)})  # fmt: skip
    finally:
        backend_mod.BridgeBackend.close = real_close
    assert len(seen["sent"]) == 3 and all(sent > 20 for sent in seen["sent"])
    assert seen["states"] == [choice("STATUS", "State", "IDLE")] * 3, "every node got the stop and disarmed"


def test_backend_arms_the_robots_together_so_none_waits_out_its_watchdog(tmp_path: Path, monkeypatch) -> None:
    """Connecting takes about 20 ms a robot, more on a slow link; armed one by one as each connected, the first
    robot waited for the rest without a WHEEL_CMD and latched TIMEOUT (WATCHDOG_MS) before the run's first tick."""
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import create

    real = HostLink.handshake
    delay = emulated_watchdog_s() / 3  # a slow link: 5 robots then take longer to connect than the watchdog

    def slow_handshake(self: HostLink, node: int, timeout: float = 1.0) -> dict:
        time.sleep(delay)
        return real(self, node, timeout)

    monkeypatch.setattr(HostLink, "handshake", slow_handshake)
    bus = bus_name("arm")
    p = tmp_path / "robots.yaml"
    p.write_text("emulate: true\nrobots:\n" + "".join(
        f"  - {{name: r{n}, transport: 'can:virtual:{bus}', node: {n}}}\n" for n in range(1, 6)))  # fmt: skip
    five = load_scenario("open-field", formation={"shape": "polygon", "radius": 1.0, "count": 5})
    started = time.monotonic()
    backend = create(five, robots=p)
    took = time.monotonic() - started
    try:
        states = [d.firmware.state for d in backend.emulators[0].devices]
    finally:
        backend.close()
    assert took > 1.5 * emulated_watchdog_s(), "the connections take longer than the watchdog, as the test means"
    assert states == [choice("STATUS", "State", "ARMED")] * 5, "no robot latched TIMEOUT before the first command"


def test_robots_armed_first_are_fed_zero_setpoints_while_a_slow_one_arms(tmp_path: Path) -> None:
    """A node that takes 1.5 watchdog periods to arm must not leave the others, armed in 10 ms, to latch TIMEOUT."""
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import create

    arm = choice("CONTROL", "Action", "ARM")
    hold = 1.5 * emulated_watchdog_s()
    held: list[tuple[Frame, object, float]] = []

    def slow_to_arm(devices: list[Device]) -> None:
        fw = devices[2].firmware
        real_control, real_advance = fw._on_control, fw.advance

        def on_control(frame: Frame, d, now: float) -> list[Frame]:
            if d.signals["Action"] == arm and not held:
                held.append((frame, d, now))
                return []
            return real_control(frame, d, now)

        def advance(now: float) -> list[Frame]:
            out = real_advance(now)
            if held and now - held[0][2] >= hold:
                frame, d, _ = held.pop()
                out += real_control(frame, d, now)
                held.append((frame, d, math.inf))  # armed once; later ARMs are the firmware's own business
            return out

        fw._on_control, fw.advance = on_control, advance

    p = tmp_path / "robots.yaml"
    with emulated_bus((1, 2, 3), prepare=slow_to_arm) as (url, emu):
        p.write_text("robots:\n" + "".join(f"  - {{name: r{n}, transport: '{url}', node: {n}}}\n" for n in (1, 2, 3)))
        started = time.monotonic()
        backend = create(load_scenario("open-field"), robots=p, connect_timeout=hold + 2.0)
        took = time.monotonic() - started
        try:
            states = [d.firmware.state for d in emu.devices]
        finally:
            backend.close()
    assert took >= hold, "create() waited for the slow node"
    assert states == [choice("STATUS", "State", "ARMED")] * 3, "the robots armed first did not time out meanwhile"


def test_a_node_that_never_arms_fails_the_connect_naming_it_and_the_others_end_disarmed(tmp_path: Path) -> None:
    """One robot that does not arm within the connect timeout is an error naming it and its state, and the robots
    armed meanwhile are stopped and disarmed before the error leaves: none is left armed on its last setpoint."""
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import create

    arm = choice("CONTROL", "Action", "ARM")

    def deaf_to_arm(devices: list[Device]) -> None:
        fw = devices[2].firmware
        real = fw._on_control
        fw._on_control = lambda frame, d, now: [] if d.signals["Action"] == arm else real(frame, d, now)

    p = tmp_path / "robots.yaml"
    with emulated_bus((1, 2, 3), prepare=deaf_to_arm) as (url, emu):
        p.write_text("robots:\n" + "".join(f"  - {{name: r{n}, transport: '{url}', node: {n}}}\n" for n in (1, 2, 3)))
        with pytest.raises(RuntimeError, match=r"r3: node 3 did not arm \(state IDLE\)"):
            create(load_scenario("open-field"), robots=p, connect_timeout=0.5)
        states = [d.firmware.state for d in emu.devices]
    assert states == [choice("STATUS", "State", "IDLE")] * 3


def test_the_backend_closes_at_exit_once_and_takes_the_gui_option_every_backend_gets(tmp_path: Path, monkeypatch):
    """docs/bridge.md, Exit: an atexit hook stops the robots too, and a second close (that hook, after the runner's)
    sends nothing and waits for nothing; `csmc run --gui` hands every backend gui=, which has no meaning here."""
    from csmc.scenario import load_scenario
    from firmware_bridge import backend as backend_mod

    hooks: list = []
    monkeypatch.setattr(backend_mod, "atexit", SimpleNamespace(register=hooks.append))  # this module's alone
    with emulated_bus((1, 2, 3)) as (url, _):
        p = tmp_path / "robots.yaml"
        p.write_text("robots:\n" + "".join(f"  - {{name: r{n}, transport: '{url}', node: {n}}}\n" for n in (1, 2, 3)))
        backend = backend_mod.create(load_scenario("open-field"), robots=p, gui=True)
        backend.close()
        spy, calls = Spy(url), []
        for r in backend.robots:  # what a second stop would do: each robot's stop and its wait for the DISARM
            r.stop = lambda: calls.append("stop")
            r.link.wait_for = lambda *a, **kw: calls.append("wait_for")
        backend.close()
        sent = [d.name for d in spy.drain() if d.name in ("WHEEL_CMD", "CONTROL", "ESTOP")]
        spy.close()
    assert hooks == [backend.close]
    assert sent == [] and calls == []


def test_a_late_control_tick_restarts_the_schedule_instead_of_bursting_to_catch_up() -> None:
    """step() after a stall waits a whole dt again: catching up would send the missed ticks' commands back to back."""
    from firmware_bridge.backend import BridgeBackend

    b = object.__new__(BridgeBackend)
    b._deadline = time.monotonic()
    time.sleep(0.2)  # a stall of ten ticks
    late = time.monotonic()  # the late tick restarts the schedule no earlier than this
    b.step(0.02)
    b.step(0.02)
    assert time.monotonic() - late >= 0.019  # a lower bound only (1 ms for clock rounding): load only lengthens it


def test_a_node_left_armed_by_a_host_that_died_is_disarmed_then_armed_with_the_others(tmp_path: Path, monkeypatch):
    """Still armed when checked, it would latch TIMEOUT while the others are, and then refuse the ARM."""
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import create

    real = HostLink.handshake
    arm = choice("CONTROL", "Action", "ARM")
    delay = 0.75 * emulated_watchdog_s()  # nodes 2 and 3 then take longer to check than node 1's watchdog

    def slow_handshake(self: HostLink, node: int, timeout: float = 1.0) -> dict:
        if node == 1:  # the host before this one armed node 1 and died
            self.send("CONTROL", 1, Action=arm)
            assert self.wait_for(1, lambda v: v.status and v.status["State"] == choice("STATUS", "State", "ARMED"), 1)
        time.sleep(delay)
        return real(self, node, timeout)

    monkeypatch.setattr(HostLink, "handshake", slow_handshake)
    p = tmp_path / "robots.yaml"
    with emulated_bus((1, 2, 3)) as (url, emu):
        p.write_text("robots:\n" + "".join(f"  - {{name: r{n}, transport: '{url}', node: {n}}}\n" for n in (1, 2, 3)))
        backend = create(load_scenario("open-field"), robots=p)
        try:
            states = [d.firmware.state for d in emu.devices]
        finally:
            backend.close()
    assert states == [choice("STATUS", "State", "ARMED")] * 3


def test_backend_close_disarms_and_estops_with_host_exit_a_node_that_stays_armed(tmp_path: Path) -> None:
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import create

    bus = f"fwclose-{time.monotonic_ns()}"
    p = tmp_path / "robots.yaml"
    p.write_text("emulate: true\nrobots:\n" + "".join(
        f"  - {{name: r{n}, transport: 'can:virtual:{bus}', node: {n}}}\n" for n in (1, 2, 3)))  # fmt: skip
    backend = create(load_scenario("open-field"), robots=p)
    fws = {d.node: d.firmware for d in backend.emulators[0].devices}
    real_control = fws[2]._on_control

    def ignores_disarm(frame: Frame, d, now: float) -> list[Frame]:
        return [] if d.signals["Action"] == choice("CONTROL", "Action", "DISARM") else real_control(frame, d, now)

    fws[2]._on_control = ignores_disarm
    spy = Spy(f"can:virtual:{bus}")
    try:
        backend.close()
        estops = [(d.node, d.signals["Reason"]) for d in spy.drain() if d.name == "ESTOP"]
    finally:
        spy.close()
    assert estops == [(2, choice("ESTOP", "Reason", "HOST_EXIT"))], "only the node that stayed armed is e-stopped"
    assert fws[2].state == choice("STATUS", "State", "ESTOP")
    assert fws[1].state == fws[3].state == choice("STATUS", "State", "IDLE"), "healthy nodes end disarmed"


def test_csmc_cli_forwards_the_robots_file(tmp_path: Path) -> None:
    import json

    from csmc.cli import main
    from csmc.runner import read_trajectory

    assert main(["run", "open-field", "--backend", "bridge", "--robots", str(_robots_yaml(tmp_path)),
                 "--duration", "2", "--quiet", "--out", str(tmp_path / "cli")]) == 0  # fmt: skip
    assert json.loads((tmp_path / "cli" / "metrics.json").read_text())["backend"] == "bridge"
    poses = read_trajectory(tmp_path / "cli" / "trajectory.csv")["poses"]
    assert (abs(poses[-1, :, :2] - poses[0, :, :2]).max(axis=-1) > 0.02).all(), "every emulated robot moved"


def test_sequence_wraps_end_to_end_without_stale_errors() -> None:
    with emulated_bus((1,)) as (url, emu):
        r = robot(url)
        r.connect()
        for _ in range(300):  # past 255 -> 0
            r.command(Twist2D(0.05, 0, 0))
            time.sleep(0.002)
        fw = emu.devices[0].firmware
        until(lambda: fw.last_seq == r.commands_sent % 256, within=2.0)
        codes = [e["Code"] for e in r.link.view(1).errors]
        last, sent = fw.last_seq, r.commands_sent
        r.stop()
        r.link.close()
    assert sent > 256, "the sequence number wrapped"
    assert choice("ERROR", "Code", "STALE_SEQ") not in codes
    assert last == sent % 256


def test_uart_link_loss_is_reported_and_nothing_is_sent(tmp_path: Path) -> None:
    from firmware_bridge.emulator.device import Device
    from firmware_bridge.emulator.links import UartPtyEmulator

    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    port = tmp_path / "ttyUSB0"  # a device name that goes with the adapter, as udev's does: the pty's own
    port.symlink_to(emu.path)  # number is soon another test process's pty, which the reopen would steal
    r = robot(f"uart:{port}")
    try:
        r.connect()
        drive(r, Twist2D(0.1, 0, 0), 0.2)
        port.unlink()
        emu.stop()  # the adapter is unplugged: the pty goes away
        until(lambda: r.link.fault is not None, within=5.0)
        time.sleep(2.5 * host.RECONNECT_PERIOD_S)  # two reopen attempts, which must find no port
        fault = r.read().fault
        sent = r.commands_sent
        r.command(Twist2D(0.1, 0, 0))
    finally:
        r.link.close()
    assert fault is not None and "link error" in fault, fault
    assert r.commands_sent == sent and r.link.reconnects == 0


def test_an_emulated_port_without_emulation_is_refused_naming_the_robot() -> None:
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import BridgeBackend

    robots = parse_robots(
        {"robots": [{"name": f"follower{i}", "transport": "uart:pty", "node": i + 1} for i in range(3)]}
    )
    with pytest.raises(ValueError, match=r"follower0, follower1, follower2: transport uart:pty is an emulated robot's"):
        BridgeBackend(load_scenario("open-field"), robots)


def test_a_leader_faster_than_the_wheels_is_refused_before_any_robot_is_armed(monkeypatch) -> None:
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import BridgeBackend, default_geometry

    slow_wheels = load_scenario("open-field", robot={"max_wheel_speed": 5.0})  # 0.20 m/s against the leader's 0.3
    top = 5.0 * default_geometry().wheel_radius
    for step in ("connect", "prepare", "request_arm"):
        monkeypatch.setattr(BridgeRobot, step, lambda *a, **kw: pytest.fail("a robot was connected and armed"))
    robots = parse_robots(
        {"robots": [{"name": f"f{i}", "transport": "can:virtual:nobody", "node": i + 1} for i in range(3)]}
    )
    with pytest.raises(ValueError, match=rf"leader.max_speed 0.3 m/s: expected at most {top:.3f} m/s.* the bridge"):
        BridgeBackend(slow_wheels, robots)


def test_backend_refuses_a_robots_file_that_does_not_fit_the_formation(tmp_path: Path) -> None:
    from csmc.scenario import load_scenario
    from firmware_bridge.backend import create

    p = tmp_path / "two.yaml"
    p.write_text("robots:\n  - {name: a, transport: 'can:virtual:nobody', node: 1}\n")
    with pytest.raises(ValueError, match="lists 1 robots; scenario open-field has 3 followers"):
        create(load_scenario("open-field"), robots=p)
    with pytest.raises(ValueError, match="needs a robots file"):
        create(load_scenario("open-field"))


def test_the_robots_files_start_poses_are_checked_against_the_map_before_any_link_opens(tmp_path: Path) -> None:
    from csmc.scenario import parse_scenario
    from csmc.worldmap import StartBlockedError
    from firmware_bridge.backend import create

    sc = parse_scenario(
        {
            "name": "moved",
            "map": {"bounds": [[-2, -4], [8, 4]], "boxes": [{"center": [-0.3, 0.52], "size": [0.2, 0.2]}]},
            "leader": {"start": [0, 0, 0], "waypoints": [[5, 0]]},
        }
    )
    p = tmp_path / "robots.yaml"
    p.write_text(
        "emulate: true\nrobots:\n"
        "  - {name: r0, transport: 'can:virtual:starts', node: 1}\n"
        "  - {name: r1, transport: 'can:virtual:starts', node: 2, start: [-0.3, 0.52, 0]}\n"
        "  - {name: r2, transport: 'can:virtual:starts', node: 3}\n"
    )
    with pytest.raises(StartBlockedError, match=r"moved: r1 starts at \(-0.30, 0.52\).*map.boxes\[0\]"):
        create(sc, robots=p)
    p.write_text(p.read_text().replace("start: [-0.3, 0.52, 0]", "start: [-1.0, 0.8, 0]"))
    world = create(sc, robots=p)  # r1's slot is under the box, but r1 stands elsewhere
    try:
        assert [r.read().pose.as_tuple()[:2] for r in world.robots][1] == (-1.0, 0.8)
    finally:
        world.close()


# ---- host.py and odometry.py: behaviour hand-made mutants survived ---------------------------------


def test_a_failed_handshake_names_the_nodes_heard_not_the_nodes_asked_about() -> None:
    """A node asked about before (its handshake failed) has a view but sent nothing: it does not "answer on it"."""
    t = ScriptedTransport()
    link = scripted_link(t)
    try:
        t.inbox.put(status_frame(2))
        assert link.wait_for(2, lambda v: v.frames > 0, 1.0)
        for asked in (5, 7):
            with pytest.raises(
                HandshakeError, match=rf"node {asked}: no FW_VERSION within 0.1 s; node 2 answers on it:"
            ):
                link.handshake(asked, timeout=0.1)
    finally:
        link.close()


def _float32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def test_a_write_outside_the_range_is_judged_by_the_float32_the_node_gets() -> None:
    """RAMP_MS=1000.00001 goes out as the float32 1000.0, which is in range (1..1000): OK 1000.0 answers it, a refusal
    does not (protocol.md, Parameters: a write is taken exactly as received, the float32 of PARAM_REQ)."""
    ok, out = (choice("PARAM_RESP", "Result", r) for r in ("OK", "OUT_OF_RANGE"))
    ramp = param("RAMP_MS")
    value = 1000.00001
    assert value > ramp.maximum and _float32(value) == 1000.0
    assert answers(ramp, value, {"Result": ok, "ParamId": ramp.id, "Value": 1000.0})
    assert not answers(ramp, value, {"Result": out, "ParamId": ramp.id, "Value": 30.0})


def param_node(defaults: dict[int, float]):
    """A scripted node's reply: every write taken as received, every PARAM_REQ answered OK with the value in force."""
    values = dict(defaults)

    def reply(frame: Frame) -> list[Frame]:
        d = decode(frame)
        if d.name != "PARAM_REQ":
            return []
        s = d.signals
        if s["Op"] == choice("PARAM_REQ", "Op", "WRITE"):
            values[s["ParamId"]] = s["Value"]
        ok = choice("PARAM_RESP", "Result", "OK")
        return [encode("PARAM_RESP", 1, Result=ok, ParamId=s["ParamId"], Value=values[s["ParamId"]])]

    return reply


def test_a_write_returns_the_value_the_node_reports_in_force() -> None:
    """PARAM_RESP carries the value now in force: the float32 of 0.1, not the 0.1 asked for."""
    kd = param("PID_KD")
    link = scripted_link(ScriptedTransport(param_node({kd.id: kd.default})))
    try:
        assert link.read_param(1, "PID_KD", timeout=1.0) == kd.default
        got = link.write_param(1, "PID_KD", 0.1, timeout=1.0)
        assert got == _float32(0.1) and got != 0.1
        assert link.read_param(1, "PID_KD", timeout=1.0) == _float32(0.1)
    finally:
        link.close()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e39])
def test_a_write_no_float32_carries_is_refused_naming_the_range_and_not_sent(bad) -> None:
    """cantools' range check lets NaN through (as a float32 NaN): the host's own check keeps it off the bus."""
    t = ScriptedTransport()
    link = scripted_link(t)
    try:
        with pytest.raises(
            ValueError, match=re.escape(f"PID_KD={bad}: expected a finite number, 0..10 V s/rad on this node")
        ):
            link.write_param(1, "PID_KD", bad, timeout=0.2)
        assert t.sent == []
    finally:
        link.close()


def test_a_refused_write_names_the_range_the_node_takes() -> None:
    """PARAM_RESP OUT_OF_RANGE to a write outside the parameter's range: the error gives the range it takes."""
    link = scripted_link(ScriptedTransport(param_answer("OUT_OF_RANGE", 30.0)))
    try:
        refused = r"node 1 refused the write of RAMP_MS=5000.0: OUT_OF_RANGE \(expected 1\.\.1000 ms\)"
        with pytest.raises(ValueError, match=refused):
            link.write_param(1, "RAMP_MS", 5000.0, timeout=1.0)
    finally:
        link.close()


def test_reads_and_handshakes_ask_every_250_ms_within_their_timeout_and_a_write_once(monkeypatch) -> None:
    """docs/bridge.md, Connect: FW_VERSION_REQ and PARAM reads are asked again every 250 ms within their timeouts; a
    PARAM write is sent once. On a node that never answers, with a clock that moves only while the host waits."""
    clock = [100.0]
    monkeypatch.setattr(host, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    t = ScriptedTransport()
    link = scripted_link(t)
    waits = []

    def wait_for(node, predicate, timeout):
        waits.append(timeout)
        clock[0] += timeout
        return False

    link.wait_for = wait_for
    try:
        with pytest.raises(HandshakeError, match="no FW_VERSION within 1.0 s"):
            link.handshake(1, timeout=1.0)
        assert waits == [0.25] * 4 and [decode(f).name for f in t.sent] == ["FW_VERSION_REQ"] * 4
        for timeout, asked in ((0.6, [0.25, 0.25, 0.1]), (0.2, [0.2])):
            waits.clear()
            t.sent.clear()
            with pytest.raises(TimeoutError, match="no PARAM_RESP for RAMP_MS"):
                link.read_param(1, "RAMP_MS", timeout=timeout)
            assert waits == pytest.approx(asked) and len(t.sent) == len(asked)
        waits.clear()
        t.sent.clear()
        with pytest.raises(TimeoutError, match="no PARAM_RESP for RAMP_MS"):
            link.write_param(1, "RAMP_MS", 50.0, timeout=1.0)
        assert waits == [1.0] and len(t.sent) == 1
    finally:
        link.close()


def test_undecodable_frames_are_counted_and_the_reader_goes_on() -> None:
    """An unknown identifier or a wrong length is dropped and counted; the link stays up and hears the next STATUS."""
    t = ScriptedTransport()
    link = scripted_link(t, stale_after=10.0)
    try:
        t.inbox.put(Frame(0x7F1, b""))  # no message has code 0x7f
        t.inbox.put(Frame(0x041, b"\x00\x01"))  # STATUS is 8 bytes
        t.inbox.put(status_frame(1))
        assert link.wait_for(1, lambda v: v.status is not None, 1.0) and link.link_up(1)
        assert link.decode_errors == 2 and link.view(1).frames == 1 and link.fault is None
    finally:
        link.close()


def test_the_gyro_gives_98_percent_of_the_yaw_by_default() -> None:
    """docs/bridge.md, read(): the yaw increment is taken 98% from the IMU gyro and 2% from the wheels."""
    n, gyro = 10, 0.3  # the wheels turn the robot at about 0.95 rad/s, the gyro says 0.3 rad/s
    wheels = GEOM.wheel_radius * n * RAD_PER_COUNT / GEOM.k / 0.01
    odo = Odometry(GEOM, Pose2D())
    _feed(odo, (-n, n, -n, n), 50, gyro)  # 0.5 s
    assert odo.encoders.theta == pytest.approx(wheels * 0.5, rel=1e-9)
    assert odo.fused.theta == pytest.approx((0.98 * gyro + 0.02 * wheels) * 0.5, rel=1e-9)


def test_a_gap_is_more_than_100_ms_between_feedback_groups() -> None:
    """docs/bridge.md, read(): 100 ms between groups is integrated, 101 ms starts afresh."""
    step = COUNTS_PER_TURN // 10
    odo = Odometry(GEOM, Pose2D())
    odo.update((0,) * 4, 0, 0.0)
    assert odo.update((step,) * 4, 100, 0.0) and odo.gaps == 0
    assert not odo.update((2 * step,) * 4, 201, 0.0) and odo.gaps == 1
    assert odo.fused.x == pytest.approx(GEOM.wheel_radius * math.tau / 10, rel=1e-9), "one tenth of a turn"
