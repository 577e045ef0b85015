"""The emulated firmware on a fake clock: state machine, watchdog, e-stop, clamping, sequence numbers, params."""

from __future__ import annotations

import math
import threading

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_bridge.emulator.firmware import Fault, Firmware, State
from firmware_bridge.protocol import choice, decode, encode
from firmware_bridge.protocol.params import BOOTLOADER_MAGIC, COUNTS_PER_TURN


def cmd(seq: int, fl: float = 5.0, fr: float = 5.0, rl: float = 5.0, rr: float = 5.0, node: int = 1):
    return encode("WHEEL_CMD", node, WheelFL=fl, WheelFR=fr, WheelRL=rl, WheelRR=rr, Seq=seq)


def control(action: str, node: int = 1):
    return encode("CONTROL", node, Action=choice("CONTROL", "Action", action))


def errors(frames) -> list[str]:
    from firmware_bridge.protocol import label

    return [label("ERROR", "Code", decode(f).signals["Code"]) for f in frames if decode(f).name == "ERROR"]


def error(frames) -> dict:
    """The signals of the first ERROR among the frames."""
    return next(decode(f) for f in frames if decode(f).name == "ERROR").signals


def resp(frames):
    return next(decode(f) for f in frames if decode(f).name == "PARAM_RESP")


def armed(t: float = 0.0) -> Firmware:
    fw = Firmware(1, t)
    fw.advance(t)
    assert errors(fw.handle(control("ARM"), t)) == []
    assert fw.state is State.ARMED
    return fw


def test_boot_sends_version_then_periodic_feedback() -> None:
    fw = Firmware(3, 0.0)
    names = [decode(f).name for f in fw.advance(0.0)]
    assert names == ["FW_VERSION"]
    fw.advance(0.05)
    names = [decode(f).name for f in fw.advance(1.05)]
    assert names.count("STATUS") == 100 and names.count("IMU") == 100 and names.count("FW_VERSION") == 1
    assert all(decode(f).node == 3 for f in fw.advance(0.2))


def test_commands_refused_unless_armed() -> None:
    fw = Firmware(1, 0.0)
    assert errors(fw.handle(cmd(1), 0.0)) == ["NOT_ARMED"]
    fw.handle(control("ARM"), 0.0)
    assert errors(fw.handle(cmd(1), 0.01)) == []
    fw.advance(0.15)
    assert fw.wheel_speeds == pytest.approx((5.0,) * 4, abs=0.1)


def test_watchdog_ramps_to_zero_and_latches_timeout() -> None:
    fw = armed()
    t = 0.0
    for seq in range(1, 50):  # 0.49 s of commands at 100 Hz
        t += 0.01
        fw.handle(cmd(seq, 10, 10, 10, 10), t)
    fw.advance(t)
    assert fw.state is State.ARMED and min(fw.wheel_speeds) > 9.5
    fw.advance(t + 0.19)
    assert fw.state is State.ARMED, "no timeout before WATCHDOG_MS"
    fw.advance(t + 0.205)
    assert fw.state is State.FAULT and fw.faults & Fault.TIMEOUT
    fw.advance(t + 0.25)
    assert max(abs(w) for w in fw.wheel_speeds) < 0.5, "stopped within 250 ms of the last command"
    assert errors(fw.handle(cmd(50), t + 0.3)) == ["FAULT_LATCHED"]
    assert errors(fw.handle(control("ARM"), t + 0.3)) == ["FAULT_LATCHED"]
    fw.handle(control("CLEAR_FAULTS"), t + 0.31)
    assert fw.state is State.IDLE and not fw.faults & Fault.TIMEOUT
    fw.handle(control("ARM"), t + 0.32)
    assert fw.state is State.ARMED


def test_heartbeat_does_not_feed_the_watchdog() -> None:
    fw = armed()
    fw.handle(cmd(1), 0.0)
    for k in range(30):
        fw.handle(encode("HEARTBEAT", 0, Counter=k, ProtoMajor=1), 0.01 * k)
    fw.advance(0.3)
    assert fw.state is State.FAULT
    status = [decode(f) for f in fw.advance(0.31) if decode(f).name == "STATUS"][-1]
    assert status.signals["HostSeen"] == 1


def test_estop_latches_until_cleared_and_stops_at_once() -> None:
    fw = armed()
    for seq in range(1, 30):
        fw.handle(cmd(seq, 10, 10, 10, 10), seq * 0.01)
    fw.handle(encode("ESTOP", 0, Reason=0), 0.30)
    assert fw.state is State.ESTOP and fw.faults & Fault.ESTOP
    fw.advance(0.40)
    assert max(abs(w) for w in fw.wheel_speeds) < 0.05
    assert errors(fw.handle(cmd(31), 0.41)) == ["FAULT_LATCHED"]
    assert errors(fw.handle(control("ARM"), 0.42)) == ["FAULT_LATCHED"]
    fw.advance(2.0)
    assert fw.state is State.ESTOP, "e-stop stays latched however long"
    fw.handle(control("CLEAR_FAULTS"), 2.0)
    assert fw.state is State.IDLE


def test_estop_addressed_to_another_node_is_ignored() -> None:
    fw = armed()
    fw.handle(encode("ESTOP", 2, Reason=0), 0.0)
    assert fw.state is State.ARMED


def test_out_of_range_is_clamped_flagged_and_nacked() -> None:
    fw = armed()
    out = fw.handle(cmd(1, 40.0, -5.0, -60.0, 5.0), 0.0)
    err = error(out)
    assert errors(out) == ["OUT_OF_RANGE"] and err["Detail"] == 0b0101 and err["Seq"] == 1
    assert err["OffendingId"] == cmd(1).arbitration_id
    frames = fw.advance(0.15)
    status = [decode(f).signals for f in frames if decode(f).name == "STATUS"]
    assert status[0]["Faults"] & int(Fault.CLAMPED) and not status[-1]["Faults"] & int(Fault.CLAMPED)
    limit = fw.params["MAX_WHEEL_SPEED"]
    assert fw.wheel_speeds[0] == pytest.approx(limit, rel=0.05)
    assert fw.wheel_speeds[2] == pytest.approx(-limit, rel=0.05)
    assert fw.wheel_speeds[1] == pytest.approx(-5.0, rel=0.05)


def test_sequence_duplicates_reorders_and_wraparound() -> None:
    fw = armed()
    assert errors(fw.handle(cmd(250), 0.0)) == []  # first after ARM: any Seq
    assert errors(fw.handle(cmd(250), 0.01)) == ["STALE_SEQ"]  # duplicate
    assert errors(fw.handle(cmd(252), 0.02)) == []  # a gap (lost frame) is fine
    assert errors(fw.handle(cmd(251), 0.03)) == ["STALE_SEQ"]  # reordered
    for s in (253, 254, 255, 0, 1):  # wrap-around
        assert errors(fw.handle(cmd(s), 0.04)) == [], s
    assert fw.last_seq == 1
    assert errors(fw.handle(cmd(200), 0.05)) == ["STALE_SEQ"]  # more than half the ring behind


def test_stale_sequence_does_not_feed_the_watchdog() -> None:
    fw = armed()
    fw.handle(cmd(5), 0.0)
    for k in range(1, 30):
        fw.handle(cmd(5), 0.01 * k)
    fw.advance(0.3)
    assert fw.state is State.FAULT


def test_params_read_write_and_range() -> None:
    fw = Firmware(1, 0.0)
    wid = choice("PARAM_REQ", "ParamId", "WATCHDOG_MS")
    r = resp(fw.handle(encode("PARAM_REQ", 1, Op=1, ParamId=wid, Value=500.0), 0.0)).signals
    assert r["Result"] == 0 and r["Value"] == 500.0 and fw.params["WATCHDOG_MS"] == 500.0
    r = resp(fw.handle(encode("PARAM_REQ", 1, Op=1, ParamId=wid, Value=5.0), 0.0)).signals
    assert r["Result"] == choice("PARAM_RESP", "Result", "OUT_OF_RANGE") and r["Value"] == 500.0
    r = resp(fw.handle(encode("PARAM_REQ", 1, Op=0, ParamId=6, Value=0.0), 0.0)).signals
    assert r["Result"] == 0 and r["Value"] == pytest.approx(30.0)
    fw.handle(control("ARM"), 0.0)
    fw.handle(cmd(1), 0.0)
    fw.advance(0.4)
    assert fw.state is State.ARMED, "a 500 ms watchdog does not fire at 400 ms"


def test_bootloader_needs_magic_and_idle() -> None:
    fw = armed()
    assert errors(fw.handle(encode("ENTER_BOOTLOADER", 1, Magic=BOOTLOADER_MAGIC), 0.0)) == ["NOT_IDLE"]
    fw.handle(control("DISARM"), 0.0)
    assert errors(fw.handle(encode("ENTER_BOOTLOADER", 1, Magic=1234), 0.0)) == ["BAD_MAGIC"]
    assert not fw.bootloader_requested
    assert errors(fw.handle(encode("ENTER_BOOTLOADER", 1, Magic=BOOTLOADER_MAGIC), 0.0)) == []
    assert fw.bootloader_requested


def test_wrong_length_is_nacked_and_not_acted_on() -> None:
    from firmware_bridge.protocol import Frame

    fw = armed()
    out = fw.handle(Frame(cmd(1).arbitration_id, b"\x01\x02"), 0.0)
    assert errors(out) == ["BAD_LENGTH"] and fw.last_seq == 0


def test_a_broadcast_of_other_messages_is_ignored_whatever_its_length() -> None:
    """Broadcast is honoured for ESTOP and HEARTBEAT only: a wrong-length one gets no BAD_LENGTH from every node."""
    from firmware_bridge.protocol import Frame

    fw = armed()
    assert fw.handle(Frame(control("DISARM", node=0).arbitration_id, b"\x03\x00"), 0.0) == []
    assert fw.handle(control("DISARM", node=0), 0.0) == [] and fw.state is State.ARMED


def test_arm_refused_for_a_latched_fault_reports_only_the_latched_bits() -> None:
    fw = armed()
    fw.handle(cmd(1, fl=40.0), 0.0)  # clamped: CLAMPED is set until the next STATUS
    fw.handle(encode("ESTOP", 1, Reason=0), 0.0)
    out = fw.handle(control("ARM"), 0.0)
    err = error(out)
    assert errors(out) == ["FAULT_LATCHED"] and err["Detail"] == int(Fault.ESTOP)


def test_encoders_count_1320_per_turn_and_imu_sees_rotation() -> None:
    fw = armed()
    w = 2 * math.pi  # one turn per second
    t = 0.0
    for seq in range(1, 201):
        t = seq * 0.01
        fw.handle(cmd(seq % 256, w, w, w, w), t)
        fw.advance(t)
    ticks = [w.ticks for w in fw.plant.wheels]
    # two seconds at 1 turn/s less the ~20 ms spin-up
    assert all(2 * COUNTS_PER_TURN * 0.95 < k < 2 * COUNTS_PER_TURN for k in ticks)
    spin = armed()
    for seq in range(1, 101):  # rotate in place counter-clockwise: FL, RL backwards
        frames = spin.handle(cmd(seq, -5, 5, -5, 5), seq * 0.01)
    gyro = [decode(f).signals["GyroZ"] for f in frames if decode(f).name == "IMU"][-1]
    assert gyro > 0.5 and spin.plant.pose[2] > 0.5


def test_reboot_restarts_uptime_state_and_parameters() -> None:
    from firmware_bridge.emulator.device import Device

    dev = Device(1, "can", 0.0)
    dev.poll(0.0)
    wid = choice("PARAM_REQ", "ParamId", "WATCHDOG_MS")
    dev.on_frame(encode("PARAM_REQ", 1, Op=1, ParamId=wid, Value=900.0), 0.5)
    dev.on_frame(control("ARM"), 0.5)
    assert dev.firmware.params["WATCHDOG_MS"] == 900.0 and dev.firmware.state is State.ARMED
    resets = dev.resets
    dev.on_frame(control("REBOOT"), 1.0)
    assert dev.resets == resets + 1 and dev.mode == "app"
    assert dev.firmware.state is State.IDLE and dev.firmware.params["WATCHDOG_MS"] == 200.0
    frames = [decode(f) for f in dev.poll(1.05)]
    assert frames[0].name == "FW_VERSION", "a rebooted node announces itself"
    uptime = [d.signals["Uptime"] for d in frames if d.name == "STATUS"]
    assert uptime and uptime[-1] <= 50


def test_emulator_clock_does_not_count_a_frozen_process() -> None:
    import time

    from firmware_bridge.emulator.device import Device
    from firmware_bridge.emulator.links import MAX_STALL_S, CanEmulator

    link = CanEmulator([Device(1, "can", time.monotonic())], f"can:virtual:clock-{time.monotonic_ns()}")
    try:
        r0, t0 = time.monotonic(), link.clock()
        time.sleep(0.005)
        t1, r1 = link.clock(), time.monotonic()
        if r1 - r0 < MAX_STALL_S:
            assert t1 - t0 == pytest.approx(r1 - r0, abs=1e-3), "normal turns run on wall time"
        time.sleep(0.3)  # the whole process stalls (as if throttled)
        t2, r2 = link.clock(), time.monotonic()
        assert t2 - t1 <= MAX_STALL_S + 1e-3 and link.lost >= (r2 - r1) - MAX_STALL_S - 1e-3
    finally:
        link.stop()


@settings(max_examples=60, deadline=None)
@given(
    speeds=st.lists(st.floats(-400.0, 400.0), min_size=4, max_size=4),
    angle=st.floats(-1e6, 1e6),
    uptime=st.floats(0.0, 1e7),
    seq=st.integers(0, 255),
)
def test_feedback_values_are_in_range_so_the_unchecked_encoding_changes_nothing(speeds, angle, uptime, seq) -> None:
    """The feedback skips cantools' range checks for speed; that is safe only if every value is saturated first."""
    import firmware_bridge.emulator.firmware as firmware

    fw = Firmware(1, 0.0)
    fw.last_seq = seq
    for w, s in zip(fw.plant.wheels, speeds, strict=True):
        w.speed, w.angle = s, angle
    fw.plant._twist = (speeds[0], speeds[1], speeds[2] / 10)
    fw.plant._accel = (speeds[2] * 10, speeds[3] * 10)
    checked, me = [], threading.get_ident()

    def both(name, node, *, strict=True, **signals):
        if threading.get_ident() == me:  # not an emulator thread another test left running in this process
            checked.append(encode(name, node, **signals))  # a ProtocolError here: a value out of its DBC range
        return encode(name, node, strict=strict, **signals)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(firmware, "encode", both)
        frames = fw._feedback(uptime)
    assert [decode(f).name for f in frames] == ["STATUS", "WHEEL_TICKS", "WHEEL_VEL", "IMU"]
    assert frames == checked


@settings(max_examples=40, deadline=None)
@given(
    pose=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi)),
    steps=st.integers(1, 50),
    nudge=st.sampled_from([0.0, 1e-300, -1e-12]),
)
def test_a_plant_at_rest_skips_its_step_exactly_as_the_full_step_would_leave_it(pose, steps, nudge) -> None:
    """Idle emulated robots skip their physics; the skip must be the full step's own result, and only at rest."""
    from firmware_bridge.emulator.motor import Plant

    fast, full = Plant(pose=pose), Plant(pose=pose)
    fast.wheels[1].speed = full.wheels[1].speed = nudge
    full._at_rest = lambda: False
    for _ in range(steps):
        fast.step((0.0,) * 4, 0.002, (0.5, 2.0, 0.0))
        full.step((0.0,) * 4, 0.002, (0.5, 2.0, 0.0))
    assert (fast.pose, fast.twist, fast._accel, fast.wheels) == (full.pose, full.twist, full._accel, full.wheels)


def test_several_nodes_on_one_emulated_adapter_go_out_in_one_write_a_tick() -> None:
    """One pty write a frame, each waiting out a slow reader, let three nodes' STATUS fall 650-790 ms apart where
    one node's fell 29 ms apart; a tick's frames now go out together, and a full pty drops them together."""
    import os
    import time

    from firmware_bridge.emulator.device import Device
    from firmware_bridge.emulator.links import SlcanPtyEmulator

    emu = SlcanPtyEmulator([Device(n, "can", time.monotonic()) for n in (1, 2, 3)])
    writes: list[bytes] = []
    real_write = emu.pty.write
    emu.pty.write = lambda data, patience=0.05: (writes.append(bytes(data)), real_write(data, patience))[1]
    host = os.open(emu.path, os.O_RDWR | os.O_NONBLOCK)
    emu.start()
    try:
        os.write(host, b"S8\rO\r")  # open the adapter at 1 Mbit/s, as python-can's slcan does
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            try:
                os.read(host, 65536)
            except BlockingIOError:
                time.sleep(0.002)
    finally:
        emu.stop()
        os.close(host)
    frame_writes = [w for w in writes if w.startswith(b"t")]
    frames = sum(w.count(b"\rt") + 1 for w in frame_writes)
    assert frames >= 100, f"{frames} frames in 0.5 s from three nodes"
    assert 2 * len(frame_writes) < frames, f"{len(frame_writes)} writes for {frames} frames"


# Raw frames and answers as docs/protocol.md lays them out (id = priority code << 4 | node; little-endian fields), so
# these tests do not share the encoder, or the tables, the emulator answers with.
CONTROL_1, ERROR_1, PARAM_REQ_1, PARAM_RESP_1 = 0x011, 0x031, 0x0B1, 0x0C1


def booted() -> Firmware:
    """Node 1 past its boot FW_VERSION, so what it sends next is an answer."""
    fw = Firmware(1, 0.0)
    fw.advance(0.0)
    return fw


def raw_answers(fw: Firmware, ident: int, data: bytes) -> list[tuple[int, bytes]]:
    from firmware_bridge.protocol import Frame

    return [(f.arbitration_id, bytes(f.data)) for f in fw.handle(Frame(ident, data), 0.0)]


@pytest.mark.parametrize("action", [0, 5, 9, 255])
def test_control_with_an_unknown_action_is_bad_value_naming_it(action: int) -> None:
    """protocol.md, Error codes: 8 BAD_VALUE, CONTROL with an unknown Action, Detail the Action. ERROR (DLC 5):
    OffendingId bits 0-10, Code byte 2, Seq byte 3 (0 for other messages than WHEEL_CMD), Detail byte 4."""
    fw = booted()
    assert raw_answers(fw, CONTROL_1, bytes([action])) == [(ERROR_1, bytes([0x11, 0x00, 8, 0, action]))]
    assert fw.state is State.IDLE, "refused, not acted on"


@pytest.mark.parametrize("op", [0, 1])
@pytest.mark.parametrize("param_id", [0, 7, 200])
def test_an_unknown_param_id_is_answered_unknown_param(op: int, param_id: int) -> None:
    """protocol.md, Parameters: an unknown ParamId (the table has 1-6) is Result UNKNOWN_PARAM, 1. PARAM_RESP (DLC 6):
    Result byte 0, ParamId byte 1, Value bytes 2-5."""
    fw = booted()
    before = dict(fw.params)
    ((ident, data),) = raw_answers(fw, PARAM_REQ_1, bytes([op, param_id]) + bytes(4))
    assert (ident, len(data), data[0], data[1]) == (PARAM_RESP_1, 6, 1, param_id)
    assert fw.params == before


@pytest.mark.parametrize("op", [2, 3, 255])
def test_an_op_neither_read_nor_write_is_answered_bad_op_and_writes_nothing(op: int) -> None:
    """protocol.md: Op 0 READ, 1 WRITE, and PARAM_RESP Result 3 BAD_OP; the answer carries the value after the
    request, which is the one a READ then gives: the Value sent (500 ms, in range) was not written."""
    import struct

    fw = booted()
    watchdog = 1  # ParamId 1 WATCHDOG_MS
    ((ident, data),) = raw_answers(fw, PARAM_REQ_1, bytes([op, watchdog]) + struct.pack("<f", 500.0))
    ((_, read),) = raw_answers(fw, PARAM_REQ_1, bytes([0, watchdog]) + bytes(4))
    assert (ident, len(data), data[0], data[1]) == (PARAM_RESP_1, 6, 3, watchdog)
    assert read[0] == 0 and data[2:] == read[2:] and struct.unpack("<f", read[2:])[0] != 500.0


@settings(max_examples=50, deadline=None)
@given(last=st.integers(0, 255), step=st.integers(0, 255))
@example(last=0, step=128)
@example(last=200, step=127)
@example(last=255, step=1)
@example(last=9, step=0)
def test_a_seq_is_accepted_exactly_when_it_is_1_to_127_ahead(last: int, step: int) -> None:
    """protocol.md, Sequence numbers: after LastSeq, a command is accepted when (Seq - LastSeq) mod 256 is 1..127,
    anything else (a duplicate, 128 or more ahead, i.e. behind) is STALE_SEQ."""
    fw = armed()
    fw.handle(cmd(last), 0.0)  # the first command after ARM is always accepted
    got = errors(fw.handle(cmd((last + step) % 256), 0.01))
    assert got == ([] if 1 <= step <= 127 else ["STALE_SEQ"])


def test_a_setpoint_exactly_at_max_wheel_speed_is_not_clamped() -> None:
    """protocol.md, Clamping: only |setpoint| > MAX_WHEEL_SPEED is clamped; one at the limit is applied unchanged."""
    fw = armed()
    limit = fw.params["MAX_WHEEL_SPEED"]
    assert errors(fw.handle(cmd(1, limit, -limit, 0, 0), 0.0)) == []
    status = next(decode(f) for f in fw.advance(0.02) if decode(f).name == "STATUS")
    assert not status.signals["Faults"] & Fault.CLAMPED


def test_host_seen_is_1_only_within_500_ms_of_a_heartbeat() -> None:
    """protocol.md, STATUS.HostSeen: 1 while a HEARTBEAT arrived within the last 500 ms, else 0 (none at boot)."""

    def host_seen(fw: Firmware, t: float) -> int:
        return [decode(f) for f in fw.advance(t) if decode(f).name == "STATUS"][-1].signals["HostSeen"]

    fw = Firmware(1, 0.0)
    assert host_seen(fw, 0.1) == 0
    fw.handle(encode("HEARTBEAT", 0, Counter=0, ProtoMajor=1), 0.1)
    assert host_seen(fw, 0.55) == 1
    assert host_seen(fw, 0.7) == 0


def test_fault_latched_names_the_latched_faults_in_its_detail() -> None:
    """protocol.md, ERROR.Detail: FAULT_LATCHED carries the latched Faults bits (TIMEOUT 1, ESTOP 2), for a
    WHEEL_CMD and for an ARM alike."""
    fw = armed()
    fw.advance(0.3)  # no command: the watchdog latches TIMEOUT
    assert (error(fw.handle(cmd(1), 0.3))["Detail"], error(fw.handle(control("ARM"), 0.3))["Detail"]) == (1, 1)
    fw.handle(encode("ESTOP", 1, Reason=0), 0.31)
    assert error(fw.handle(cmd(2), 0.32))["Detail"] == 3 and error(fw.handle(control("ARM"), 0.32))["Detail"] == 3


def test_uptime_counts_milliseconds_past_16_bits() -> None:
    """protocol.md, STATUS.Uptime: milliseconds since reset in 32 bits, so 70 s of uptime reads 70000-odd."""
    fw = Firmware(1, 0.0)
    fw.boot_time = -70.0  # booted 70 s ago
    status = [decode(f) for f in fw.advance(0.01) if decode(f).name == "STATUS"][-1]
    assert status.signals["Uptime"] == 70_010
