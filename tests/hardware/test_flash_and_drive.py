"""Flash-and-drive: the same checks on a real robot (--bridge URL --node N [--firmware FW]) and on the emulator.

Square-closure tolerance: after a 1 m square driven on odometry, the robot is back within 5 cm and 3 deg
of its start (docs/bridge.md). The emulator checks it against its ground truth; on hardware the suite checks
that odometry and gyro agree to the same tolerance, and the operator checks the floor mark.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from fw_helpers import STARVED_HEAR_S

import firmware_bridge.flash.can
import firmware_bridge.flash.uart
from csmc.types import Twist2D
from firmware_bridge.bridge_robot import BridgeRobot
from firmware_bridge.host import HostLink
from firmware_bridge.image import build_image, load_image, read_descriptor
from firmware_bridge.protocol import PROTO_MAJOR, PROTOCOL_HASH, Frame, choice, frame_id, label
from firmware_bridge.protocol.params import BOOTLOADER_MAGIC, COUNTS_PER_TURN

pytestmark = pytest.mark.xdist_group("robot")  # one test process drives the robot, in this file's order

CLOSURE_M = 0.05
CLOSURE_RAD = math.radians(3.0)
STOP_WITHIN_S = 0.25
STOPPED = 0.5  # rad/s


def _hold(robot: BridgeRobot, wheels=None, twist=None, seconds: float = 0.5) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        robot.command_wheels(wheels) if wheels is not None else robot.command(twist)
        time.sleep(0.02)


def test_flash_then_version_handshake(target, pytestconfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An emulated target shares the test process, which a loaded machine starves: the flash gets STARVED_HEAR_S
    to hear its application (STATUS every 10 ms) instead of 0.2 s, which once heard nothing under load."""
    firmware = pytestconfig.getoption("--firmware")
    if firmware is None and target.emulator is None:
        pytest.skip("no --firmware given: nothing to flash on this robot")
    if target.emulator is not None:
        for module in (firmware_bridge.flash.can, firmware_bridge.flash.uart):
            monkeypatch.setattr(module, "HEAR_S", STARVED_HEAR_S)
    path = Path(firmware) if firmware else tmp_path / "fw-1.2.3.bin"
    if firmware is None:
        path.write_bytes(build_image((1, 2, 3), size=6000))
    address, data = load_image(path)
    if target.url.startswith("uart:"):
        from firmware_bridge.flash.uart import flash_uart

        result = flash_uart(target.url.removeprefix("uart:"), address, data, target.node)
    else:
        from firmware_bridge.flash.can import flash_can

        result = flash_can(target.url, address, data, target.node)
    expected = read_descriptor(data)
    link = HostLink(target.url)
    try:
        ver = link.handshake(target.node)
    finally:
        link.close()
    assert (ver["FwMajor"], ver["FwMinor"], ver["FwPatch"]) == expected.fw_version
    assert result.version["FwMajor"] == expected.fw_version[0]
    if target.device is not None:
        assert target.device.flash.read(address, len(data)) == data


def test_version_handshake_matches_the_host(robot: BridgeRobot) -> None:
    assert robot.version["ProtoMajor"] == PROTO_MAJOR and robot.version["ProtoHash"] == PROTOCOL_HASH
    assert robot.link.read_param(robot.node, "WATCHDOG_MS") == pytest.approx(200.0)


@pytest.mark.parametrize("wheel", range(4), ids=["FL", "FR", "RL", "RR"])
def test_each_wheel_turns_the_right_way(robot: BridgeRobot, wheel: int) -> None:
    """Counts per second on the firmware's clock (STATUS.Uptime) while only this wheel is commanded."""
    view = robot.link.view(robot.node)
    groups: list[tuple[int, tuple[int, ...], tuple[float, ...]]] = []

    def record(v) -> None:
        groups.append((int(v.status["Uptime"]), v.ticks, v.wheel_vel))

    speed = 6.0
    wheels = [0.0] * 4
    wheels[wheel] = speed
    view.listeners.append(record)
    try:
        _hold(robot, wheels=tuple(wheels), seconds=0.6)
    finally:
        view.listeners.remove(record)
    _hold(robot, wheels=(0.0,) * 4, seconds=0.1)
    steady = [g for g in groups if g[2][wheel] > 0.9 * speed]
    assert len(steady) >= 10, f"wheel {wheel} never reached {speed} rad/s: {groups[-1][2]}"
    (t0, k0, _), (t1, k1, vel) = steady[0], steady[-1]
    delta = [((a - b + 0x8000) & 0xFFFF) - 0x8000 for a, b in zip(k1, k0, strict=True)]
    rate = delta[wheel] / ((t1 - t0) / 1000.0)
    expected = speed * COUNTS_PER_TURN / math.tau
    assert rate == pytest.approx(expected, rel=0.1), f"{rate:.0f} counts/s, expected {expected:.0f}"
    assert all(abs(d) <= max(3, 0.03 * delta[wheel]) for i, d in enumerate(delta) if i != wheel), delta
    assert vel[wheel] == pytest.approx(speed, abs=0.6)
    assert all(abs(v) < 0.3 for i, v in enumerate(vel) if i != wheel), vel


def test_watchdog_fires_after_watchdog_ms_and_stops_the_wheels_within_250_ms(robot: BridgeRobot) -> None:
    """Timed on the firmware's own clock (STATUS.Uptime), so host scheduling cannot blur it: TIMEOUT latches no
    earlier than WATCHDOG_MS after the last command (the wheels at speed until then) and the wheels stop in time."""
    view = robot.link.view(robot.node)
    watchdog_ms = robot.link.read_param(robot.node, "WATCHDOG_MS")
    groups: list[tuple[int, int, float, int]] = []  # (uptime ms, LastSeq, fastest wheel, Faults) per feedback group

    def record(v) -> None:
        speed = max(abs(w) for w in v.wheel_vel)
        groups.append((int(v.status["Uptime"]), int(v.status["LastSeq"]), speed, int(v.status["Faults"])))

    view.listeners.append(record)
    try:
        _hold(robot, wheels=(10.0,) * 4, seconds=0.4)
        assert min(view.wheel_vel) > 8.0
        last_seq = robot.seq
        assert robot.link.wait_for(robot.node, lambda v: v.status["Faults"] & 1, 1.0), "TIMEOUT latched"
        time.sleep(0.1)
    finally:
        view.listeners.remove(record)
    # from the first group at speed on, LastSeq holds this test's commands (not a Seq left by an earlier session)
    spun = next(i for i, g in enumerate(groups) if g[2] > 8.0)
    first = next(i for i in range(spun + 1, len(groups)) if groups[i][1] == last_seq)
    received_after, received_by = groups[first - 1][0], groups[first][0]  # the last command arrived in between
    fired = next(g[0] for g in groups[first:] if g[3] & 1)
    assert received_after + watchdog_ms <= fired <= received_by + watchdog_ms + 20, (
        f"TIMEOUT at {fired - received_after} ms after the last command; expected {watchdog_ms:g} ms"
    )
    early = [g for g in groups[first:] if g[0] < received_after + watchdog_ms - 10]
    assert all(g[2] > 8.0 for g in early), "the wheels slowed before the watchdog's time"
    stop = next((g[0] for g in groups[first:] if g[2] < STOPPED), None)
    assert stop is not None, f"wheels still turning: {groups[-1]}"
    print(f"wheels below {STOPPED} rad/s at most {stop - received_after} ms after the last command")
    assert stop - received_after <= STOP_WITHIN_S * 1000, f"stopped {stop - received_after} ms after the last command"
    assert label("STATUS", "State", view.status["State"]) == "FAULT"
    robot.link.send("CONTROL", robot.node, Action=choice("CONTROL", "Action", "CLEAR_FAULTS"))
    assert robot.link.wait_for(robot.node, lambda v: v.status["Faults"] == 0, 2.0)


def _refusal(robot: BridgeRobot, send) -> dict:
    """Send one frame (through `send`) and return the ERROR the node answers it with."""
    view = robot.link.view(robot.node)
    before = view.error_count
    send()
    assert robot.link.wait_for(robot.node, lambda v: v.error_count > before, 0.3), "no ERROR came back"
    return dict(list(view.errors)[-1])


def _code(name: str) -> int:
    return choice("ERROR", "Code", name)


def test_refusals_follow_the_contract(robot: BridgeRobot) -> None:
    """docs/protocol.md's refusals, from raw frames: clamping, stale Seq, wrong length, bootloader guards,
    out-of-range parameters, commands while disarmed."""
    node, link = robot.node, robot.link
    view = link.view(node)
    limit = link.read_param(node, "MAX_WHEEL_SPEED")
    seq = robot.seq

    def wheel_cmd(fl: float, s: int):
        return lambda: link.send("WHEEL_CMD", node, WheelFL=fl, WheelFR=0, WheelRL=0, WheelRR=0, Seq=s)

    seq = (seq + 1) & 0xFF
    err = _refusal(robot, wheel_cmd(limit + 2.0, seq))
    assert (err["Code"], err["Detail"], err["Seq"]) == (_code("OUT_OF_RANGE"), 0b0001, seq), err
    assert link.wait_for(node, lambda v: v.status["LastSeq"] == seq, 0.2), "a clamped command is still accepted"
    err = _refusal(robot, wheel_cmd(1.0, seq))  # the same Seq again
    assert (err["Code"], err["Seq"]) == (_code("STALE_SEQ"), seq), err
    wrong = Frame(frame_id("WHEEL_CMD", node), bytes(3))
    err = _refusal(robot, lambda: link.send_frame(wrong))
    assert (err["Code"], err["Detail"]) == (_code("BAD_LENGTH"), 3), err
    err = _refusal(robot, lambda: link.send("ENTER_BOOTLOADER", node, Magic=BOOTLOADER_MAGIC ^ 1))
    assert err["Code"] == _code("BAD_MAGIC"), err
    err = _refusal(robot, lambda: link.send("ENTER_BOOTLOADER", node, Magic=BOOTLOADER_MAGIC))
    assert err["Code"] == _code("NOT_IDLE"), err
    assert label("STATUS", "State", view.status["State"]) == "ARMED", "still the application, still armed"
    with pytest.raises(ValueError, match="refused the write of WATCHDOG_MS=5.0: OUT_OF_RANGE"):
        link.write_param(node, "WATCHDOG_MS", 5.0)
    assert link.read_param(node, "WATCHDOG_MS") == pytest.approx(200.0)
    link.send("CONTROL", node, Action=choice("CONTROL", "Action", "DISARM"))
    assert link.wait_for(node, lambda v: label("STATUS", "State", v.status["State"]) == "IDLE", 2.0)
    err = _refusal(robot, wheel_cmd(1.0, (seq + 1) & 0xFF))
    assert err["Code"] == _code("NOT_ARMED"), err


@pytest.mark.parametrize("addressed", ["broadcast", "own node"])
def test_estop_latches_until_cleared(robot: BridgeRobot, addressed: str) -> None:
    view = robot.link.view(robot.node)
    _hold(robot, wheels=(8.0,) * 4, seconds=0.3)
    to = 0 if addressed == "broadcast" else robot.node
    robot.link.send("ESTOP", to, Reason=choice("ESTOP", "Reason", "OPERATOR"))
    errors_before = view.error_count
    seq = robot.seq
    end = time.monotonic() + 1.0
    while time.monotonic() < end:  # keep commanding with fresh Seqs: only the e-stop may hold the wheels
        seq = (seq + 1) & 0xFF
        robot.link.send("WHEEL_CMD", robot.node, WheelFL=8, WheelFR=8, WheelRL=8, WheelRR=8, Seq=seq)
        time.sleep(0.02)
    assert label("STATUS", "State", view.status["State"]) == "ESTOP" and view.status["Faults"] & 2
    assert max(abs(v) for v in view.wheel_vel) < STOPPED
    refused = view.error_count - errors_before
    assert refused > 20
    codes = {label("ERROR", "Code", e["Code"]) for e in list(view.errors)[-min(refused, len(view.errors)) :]}
    assert codes == {"FAULT_LATCHED"}, f"commands were refused for {codes}, not only the latched e-stop"
    robot.link.send("CONTROL", robot.node, Action=choice("CONTROL", "Action", "ARM"))
    time.sleep(0.1)
    assert label("STATUS", "State", view.status["State"]) == "ESTOP", "ARM does not clear an e-stop"
    robot.link.send("CONTROL", robot.node, Action=choice("CONTROL", "Action", "CLEAR_FAULTS"))
    assert robot.link.wait_for(robot.node, lambda v: label("STATUS", "State", v.status["State"]) == "IDLE", 2.0)
    robot.connect()
    _hold(robot, wheels=(5.0,) * 4, seconds=0.3)
    assert min(view.wheel_vel) > 4.0, "drives again after clear + arm"


def _go_to(robot: BridgeRobot, x: float, y: float, timeout: float = 8.0) -> float:
    """P-control on the fused odometry to (x, y) holding heading 0; returns the final position error."""
    end = time.monotonic() + timeout
    err = math.inf
    while time.monotonic() < end:
        p = robot.read().pose
        ex, ey = x - p.x, y - p.y
        err = math.hypot(ex, ey)
        if err < 0.005:
            break
        gain = min(0.4 / max(err, 1e-9), 2.0)
        c, s = math.cos(p.theta), math.sin(p.theta)
        robot.command(Twist2D(gain * (c * ex + s * ey), gain * (-s * ex + c * ey), -2.0 * p.theta))
        time.sleep(0.02)
    return err


def test_one_metre_square_closes_within_tolerance(robot: BridgeRobot, target) -> None:
    truth0 = target.device.firmware.plant.pose if target.device else None
    for corner in ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.0, 0.0)):
        assert _go_to(robot, *corner) < 0.01, f"did not reach {corner} on odometry ({robot.read().fault})"
    _hold(robot, twist=Twist2D(), seconds=0.2)
    s = robot.read()
    assert s.fault is None
    assert math.hypot(s.pose.x - s.odometry.x, s.pose.y - s.odometry.y) < CLOSURE_M
    assert abs(s.pose.theta - s.odometry.theta) < CLOSURE_RAD, "gyro and wheel odometry disagree"
    if truth0 is not None:
        x, y, th = target.device.firmware.plant.pose
        x0, y0, th0 = truth0
        assert math.hypot(x - x0, y - y0) < CLOSURE_M, f"closure error {math.hypot(x - x0, y - y0):.3f} m"
        assert abs(math.remainder(th - th0, math.tau)) < CLOSURE_RAD
