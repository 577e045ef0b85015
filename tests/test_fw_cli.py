"""`fwbridge` end to end: busload figures, and info/drive/record/replay/flash against emulators on ptys."""

from __future__ import annotations

import itertools
import math
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from fw_helpers import Spy, bus_name, emulated_bus, until
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.busload import bus_load, frame_bits
from firmware_bridge.cli import main
from firmware_bridge.emulator.device import Device
from firmware_bridge.emulator.links import CanEmulator, UartPtyEmulator
from firmware_bridge.image import build_image
from firmware_bridge.protocol import Frame, choice, decode, encode
from firmware_bridge.recording import read_log
from firmware_bridge.transport import Transport, TransportError, open_transport

pytestmark = pytest.mark.usefixtures("starved_host")


def test_busload_counts_worst_case_stuffing(capsys: pytest.CaptureFixture[str]) -> None:
    assert frame_bits(8) == 135 and frame_bits(0) == 55
    b = bus_load(5, 100, 100)
    # 5 x (WHEEL_CMD + STATUS + TICKS + VEL + IMU at 100 Hz, 8 bytes each) + version 1 Hz + heartbeat 10 Hz
    assert b.bits_per_second == pytest.approx(5 * (5 * 100 * 135 + 135) + 10 * frame_bits(2))
    assert b.load < 0.40
    assert main(["busload", "--robots", "5"]) == 0
    assert f"{b.load * 100:.1f}% load" in capsys.readouterr().out
    with pytest.raises(ValueError, match="expected robots >= 1"):
        bus_load(0, 100, 100)
    with pytest.raises(ValueError, match="finite rates >= 0"):
        bus_load(5, math.nan, 100)


def test_busload_gives_the_figures_of_the_docs_and_refuses_what_classic_can_has_not() -> None:
    """docs/bridge.md: 5 robots at 100 Hz + 100 Hz feedback is 2,515 frames/s (5 x 501 + 10 heartbeats) and 33.9 %
    of 1 Mbit/s; a classic CAN frame carries 0-8 bytes, and a bus has a bit rate above 0."""
    b = bus_load(5, 100, 100)
    assert b.frames_per_second == 2515 and round(b.load * 100, 1) == 33.9
    assert frame_bits(2) == 50 + 12 + 13  # HEARTBEAT: 50 stuffed bits, at most 12 stuff bits, 13 unstuffed
    for dlc in (-1, 9):
        with pytest.raises(ValueError, match=rf"dlc {dlc}: expected 0..8"):
            frame_bits(dlc)
    with pytest.raises(ValueError, match="bitrate > 0"):
        bus_load(5, 100, 100, bitrate=0)


@pytest.fixture(scope="module")
def slcan_url():
    """`fwbridge emulate --can slcan-pty` in another process, reached through python-can's slcan."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_bridge.cli", "emulate", "--can", "slcan-pty", "--node", "2",
         "--duration", "60"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    line = proc.stdout.readline()
    assert line.startswith("slcan /dev/"), line
    yield f"can:slcan:{line.split()[1]}?sleep_after_open=0"
    proc.terminate()
    proc.wait(5)


def test_info_over_slcan_from_another_process(slcan_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", "-t", slcan_url, "-n", "2"]) == 0
    out = capsys.readouterr().out
    assert "node 2" in out and "firmware 1.0.0, protocol 1.0" in out
    assert "WATCHDOG_MS" in out and "200 ms" in out


def test_drive_wheel_pattern(slcan_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["drive", "-t", slcan_url, "-n", "2", "--pattern", "wheels", "--speed", "0.05"]) == 0
    out = capsys.readouterr().out
    assert out.count("for 1.0 s") == 4 and "fault=None" in out


def drive_and_watch(args: list[str]) -> tuple[list[tuple[float, ...]], list]:
    """Run `fwbridge drive` against an in-process emulator; (ground-truth poses, decoded bus traffic)."""
    with emulated_bus((1,), tag="drive") as (url, emu):
        spy = Spy(url)
        plant = emu.devices[0].firmware.plant
        poses: list[tuple[float, ...]] = []
        done = threading.Event()

        def sample() -> None:
            while not done.wait(0.02):
                poses.append(plant.pose)

        sampler = threading.Thread(target=sample)
        sampler.start()
        try:
            assert main(["drive", "-t", url, "-n", "1", *args]) == 0
        finally:
            done.set()
            sampler.join()
        traffic = spy.drain()
        spy.close()
    return poses, traffic


def test_drive_wheels_turns_each_wheel_forward_in_order() -> None:
    _, traffic = drive_and_watch(["--pattern", "wheels", "--speed", "0.2"])
    turning = []
    for d in traffic:
        if d.name == "WHEEL_VEL":
            fast = [w for w in ("FL", "FR", "RL", "RR") if d.signals[f"Vel{w}"] > 3.0]
            assert len(fast) <= 1, f"more than one wheel turning at once: {d.signals}"
            assert min(d.signals.values()) > -0.5, f"a wheel turned backwards: {d.signals}"
            if fast and (not turning or turning[-1] != fast[0]):
                turning.append(fast[0])
    assert turning == ["FL", "FR", "RL", "RR"]


def test_drive_ends_with_the_fault_when_the_node_falls_silent(capsys: pytest.CaptureFixture[str]) -> None:
    """The node goes silent 0.3 s into the wheels pattern (FL, FR, RL, RR, a second each): the drive stops on the
    stale link, so it never commands RR, 2.7 s later. Counted from the silence, not from the call, whose connect
    and handshake a starved CI host can stretch by seconds (4.9 s for the whole call was seen)."""
    with emulated_bus((1,), tag="silent-drive") as (url, emu):
        spy = Spy(url)
        fw = emu.devices[0].firmware
        silenced: list[float] = []

        def fall_silent_once_driving() -> None:
            until(lambda: fw.state == choice("STATUS", "State", "ARMED"), 5.0)
            time.sleep(0.3)
            fw._feedback = lambda t: []
            silenced.append(time.monotonic())

        silencer = threading.Thread(target=fall_silent_once_driving)
        silencer.start()
        code = main(["drive", "-t", url, "-n", "1", "--pattern", "wheels", "--speed", "0.2"])
        silencer.join()
        assert silenced, "the node never armed, so it was never silenced"
        took = time.monotonic() - silenced[0]
        armed = fw.state == choice("STATUS", "State", "ARMED")
        commands = [d.signals for d in spy.drain() if d.name == "WHEEL_CMD"]
        spy.close()
    err = capsys.readouterr().err
    assert code == 1 and f"fwbridge drive: node1 (node 1, {url}): link stale: no STATUS from node 1" in err, err
    assert "; the stop (zero setpoints, DISARM) was sent, and the drive ends" in err, err
    assert any(c["WheelFL"] > 1.0 for c in commands), "the pattern had begun"
    assert not any(c["WheelRR"] != 0.0 for c in commands), f"the pattern went on {took:.1f} s without feedback"
    assert commands[-1] == {"WheelFL": 0.0, "WheelFR": 0.0, "WheelRL": 0.0, "WheelRR": 0.0, "Seq": commands[-1]["Seq"]}
    assert not armed, "the silent node was disarmed"


class Unplugged(Transport):
    """A virtual bus whose adapter goes away once `after` WHEEL_CMDs went out: every send fails from then on."""

    def __init__(self, url: str, after: int) -> None:
        self.inner = open_transport(url)
        self.url = self.inner.url
        self.after = after

    def send(self, frame: Frame) -> None:
        if self.after <= 0:
            raise TransportError("adapter unplugged (injected)")
        self.after -= decode(frame).name == "WHEEL_CMD"
        self.inner.send(frame)

    def recv(self, timeout: float | None) -> Frame | None:
        return self.inner.recv(timeout)

    def close(self) -> None:
        self.inner.close()


def test_drive_on_a_link_that_died_says_the_stop_could_not_be_sent(monkeypatch, capsys) -> None:
    """It said "the wheels were stopped" though neither the stop nor the link's LINK_LOST ESTOP could go out."""
    from firmware_bridge import host

    opened: list[Unplugged] = []

    def opener(url: str) -> Unplugged:
        if opened:
            raise TransportError("no such adapter (injected)")
        opened.append(Unplugged(url, after=15))
        return opened[-1]

    link = host.HostLink
    monkeypatch.setattr(host, "HostLink", lambda url: link(url, opener=opener))
    with emulated_bus((1,), tag="unplugged-drive") as (url, emu):
        fw = emu.devices[0].firmware
        code = main(["drive", "-t", url, "-n", "1", "--pattern", "wheels", "--speed", "0.2"])
        timed_out = until(lambda: fw.faults & 1, within=3.0)  # TIMEOUT
        state = fw.state
    err = capsys.readouterr().err
    assert code == 1 and f"fwbridge drive: node1 (node 1, {url}): link error on" in err and "adapter unplugged" in err
    assert "; the stop could not be sent, so the firmware's watchdog stops the wheels WATCHDOG_MS (200 ms" in err, err
    assert timed_out and state == choice("STATUS", "State", "FAULT"), "the watchdog, not a stop, ended the driving"


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_drive_stopped_by_kill_or_a_dropped_session_disarms_the_robot(signame, capsys, monkeypatch) -> None:
    """Python's default for these signals ended the process at once: the robot drove on until its watchdog."""
    import os
    import signal

    from firmware_bridge import cli

    sig = getattr(signal, signame)
    before = signal.getsignal(sig)
    real_once, commands = cli._drive_once, []

    def once(robot, target) -> None:
        commands.append(target)
        if len(commands) == 15:  # 0.3 s into the pattern, from the main thread, where the handler runs
            os.kill(os.getpid(), sig)
            os.kill(os.getpid(), sig)  # a dropped session sends more than one: the stop must still finish
        real_once(robot, target)

    monkeypatch.setattr(cli, "_drive_once", once)
    with emulated_bus((1,), tag="term-drive") as (url, emu):
        fw = emu.devices[0].firmware
        code = main(["drive", "-t", url, "-n", "1", "--pattern", "wheels", "--speed", "0.2"])
        until(lambda: fw.state != choice("STATUS", "State", "ARMED"), within=2.0)  # the DISARM, handled
        state, faults = fw.state, int(fw.faults)
    assert code == 128 + sig and f"fwbridge drive: {signame}" in capsys.readouterr().err
    assert len(commands) == 15, "the pattern ended at the signal"
    assert state == choice("STATUS", "State", "IDLE") and faults == 0, "stopped and disarmed, not timed out"
    assert signal.getsignal(sig) is before, "the handler before is back"


def test_drive_square_visits_the_corners_in_order_and_closes() -> None:
    poses, _ = drive_and_watch(["--pattern", "square", "--speed", "0.7"])
    corners = ((1, 0), (1, 1), (0, 1))

    def first_near(corner: tuple[int, int], after: int) -> int:
        return next(i for i, p in enumerate(poses) if i > after and math.dist(p[:2], corner) < 0.2)

    visits = [-1]
    for c in corners:
        visits.append(first_near(c, visits[-1]))
    assert visits[1] < visits[2] < visits[3]
    x, y, theta = poses[-1]
    assert math.hypot(x, y) < 0.15 and abs(theta) < 0.1, f"square did not close: {poses[-1]}"


def test_drive_spin_turns_left_then_back_on_the_spot() -> None:
    poses, _ = drive_and_watch(["--pattern", "spin", "--speed", "0.3"])
    yaw = [0.0]
    for (_, _, a), (_, _, b) in itertools.pairwise(poses):
        yaw.append(yaw[-1] + math.remainder(b - a, math.tau))
    peak = max(range(len(yaw)), key=yaw.__getitem__)
    assert yaw[peak] == pytest.approx(0.6 * 3.0, abs=0.3), "3 s at 2 x 0.3 rad/s counter-clockwise"
    assert 0.3 < peak / len(yaw) < 0.7 and abs(yaw[-1]) < 0.3, "then as far clockwise"
    assert max(math.hypot(x, y) for x, y, _ in poses) < 0.05, "on the spot"


def test_record_and_replay_a_can_log(slcan_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "bus.asc"
    assert main(["record", "-t", slcan_url, str(log), "--duration", "0.5"]) == 0
    frames = list(read_log(log))
    # 200 frames at the nominal 100 Hz x 4 feedback frames; ten periods are a stream, also on a starved host
    assert len(frames) >= 40 and {decode(f).name for f in frames} >= {"STATUS", "IMU"}
    url = f"can:virtual:{bus_name('replay')}"
    spy = Spy(url)
    assert main(["replay", "-t", url, str(log), "--speed", "0"]) == 0
    received = spy.frames()
    spy.close()
    assert f"replayed {len(frames)} frames" in capsys.readouterr().out
    assert [(f.arbitration_id, f.data) for f in received] == [(f.arbitration_id, f.data) for f in frames]


def test_replay_leaves_out_the_hosts_commands_unless_asked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A log taken beside a host holds its CLEAR_FAULTS, ARM and WHEEL_CMD: replayed, they would clear an e-stop
    and drive the robot."""
    from firmware_bridge.recording import FramedLogWriter

    log = tmp_path / "host.fwlog"
    writer = FramedLogWriter(log)
    feedback = encode("STATUS", 1, State=1, HostSeen=0, Faults=0, LastSeq=0, Uptime=5)
    commands = [
        encode("CONTROL", 1, Action=choice("CONTROL", "Action", "CLEAR_FAULTS")),
        encode("CONTROL", 1, Action=choice("CONTROL", "Action", "ARM")),
        encode("WHEEL_CMD", 1, WheelFL=10, WheelFR=10, WheelRL=10, WheelRR=10, Seq=1),
    ]
    for i, fr in enumerate([feedback, *commands]):
        writer(Frame(fr.arbitration_id, fr.data, 1.0 + 0.01 * i))
    writer.stop()
    for flags, ids in (
        ([], [feedback.arbitration_id]),
        (["--with-commands"], [feedback.arbitration_id] + [c.arbitration_id for c in commands]),
    ):
        url = f"can:virtual:{bus_name('guard')}"
        spy = Spy(url)
        assert main(["replay", "-t", url, str(log), "--speed", "0", *flags]) == 0
        received = [fr.arbitration_id for fr in spy.frames()]
        spy.close()
        assert received == ids
    out = capsys.readouterr().out
    assert "replayed 1 frames" in out and "left out 3 host commands (--with-commands sends them)" in out
    assert "replayed 4 frames" in out


def test_replay_of_a_fwlog_keeps_frames_and_spacing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from firmware_bridge.recording import FramedLogWriter

    log = tmp_path / "u.fwlog"
    writer = FramedLogWriter(log)
    sent = [Frame(0x41 + (i % 3), bytes([i]) * (i % 9), 100.0 + 0.05 * i) for i in range(8)]
    for f in sent:
        writer(f)
    writer.stop()
    url = f"can:virtual:{bus_name('fwreplay')}"
    spy = Spy(url)
    assert main(["replay", "-t", url, str(log), "--speed", "2"]) == 0
    received = spy.frames()
    spy.close()
    assert "replayed 8 frames" in capsys.readouterr().out
    assert [(f.arbitration_id, f.data) for f in received] == [(f.arbitration_id, f.data) for f in sent]
    span = received[-1].timestamp - received[0].timestamp
    assert 0.15 <= span < 0.6, f"0.35 s of log at speed 2 should take about 0.175 s, took {span:.3f} s"


def test_flash_over_can_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fw = tmp_path / "fw.bin"
    fw.write_bytes(build_image((4, 2, 0), size=2200))
    with emulated_bus((3,), tag="cliflash") as (url, emu):
        assert main(["flash", "--can", url.removeprefix("can:"), str(fw), "--node", "3"]) == 0
        assert "verified; node 3 runs firmware 4.2.0" in capsys.readouterr().out
        assert emu.devices[0].flash.read(0x08000000, 2200) == fw.read_bytes()
        bystander = CanEmulator([Device(5, "can", time.monotonic())], url)
        bystander.start()
        try:
            assert main(["flash", "--can", url, str(fw), "--node", "3"]) == 1
        finally:
            bystander.stop()
    err = capsys.readouterr().err
    assert "refusing to flash node 3" in err and re.search(r"node 5 \([^)]*STATUS", err) and "--bootloader-bus" in err


def test_uart_record_is_a_framed_log_and_flash_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    try:
        assert main(["record", "-t", f"uart:{emu.path}", str(tmp_path / "u.asc"), "--duration", "0.1"]) == 2
        assert "expected a .fwlog" in capsys.readouterr().err
        assert main(["record", "-t", f"uart:{emu.path}", str(tmp_path / "u.fwlog"), "--duration", "0.3"]) == 0
        frames = list(read_log(tmp_path / "u.fwlog"))
        assert len(frames) > 50 and all(decode(f).node == 1 for f in frames)
        assert frames[-1].timestamp > frames[0].timestamp
        fw = tmp_path / "fw.bin"
        fw.write_bytes(build_image((3, 1, 4), size=2500))
        assert main(["flash", "--uart", emu.path, str(fw)]) == 0
        assert "verified; node 1 runs firmware 3.1.4" in capsys.readouterr().out
        fw.write_bytes(build_image((3, 1, 5), size=2500))
        assert main(["flash", "--uart", f"uart:{emu.path}", str(fw)]) == 0, "the transport URL's prefix, as --can's"
        assert "verified; node 1 runs firmware 3.1.5" in capsys.readouterr().out
    finally:
        emu.stop()


def test_bad_input_is_a_clear_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["info", "-t", "bogus"]) == 2
    assert "expected can:INTERFACE:CHANNEL" in capsys.readouterr().err
    assert main(["flash", "--can", "virtual:x", str(tmp_path / "none.bin")]) == 2
    assert "no such firmware file" in capsys.readouterr().err
    assert main(["flash", "--uart", "/dev/null", str(tmp_path)]) == 2
    assert f"{tmp_path}: is a directory; expected a .bin or .hex firmware file" in capsys.readouterr().err


@pytest.mark.parametrize(
    "url", ["uart:loop://?baud=9600", "uart:loop://?timeout=1", "uart:loop://?baudrate=abc", "can:nosuchbus:0"]
)
def test_a_transport_url_the_interface_refuses_is_bad_input(url: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2, as docs/bridge.md's exit codes say of a malformed transport URL; a link that fails is 1."""
    assert main(["info", "-t", url]) == 2
    assert capsys.readouterr().err.startswith(f"fwbridge info: {url}: ")


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["replay", "-t", "can:virtual:x", "f.log", "--speed", "-1"], "expected a time scale >= 0"),
        (["replay", "-t", "can:virtual:x", "f.log", "--speed", "nan"], "expected a time scale >= 0"),
        (["info", "-t", "can:virtual:x", "--node", "0"], "expected a node number 1-15 (0 is the broadcast address)"),
        (["drive", "-t", "can:virtual:x", "-n", "16"], "expected a node number 1-15"),
        (["flash", "--can", "virtual:x", "fw.bin", "-n", "x"], "expected a node number 1-15"),
        (["busload", "--command-rate", "nan"], "argument --command-rate: expected a finite rate in Hz >= 0"),
        (["busload", "--feedback-rate", "inf"], "argument --feedback-rate: expected a finite rate in Hz >= 0"),
        (["busload", "--robots", "0"], "argument --robots: expected a robot count 1-15"),
        (["busload", "--bitrate", "0"], "argument --bitrate: expected a classic CAN bit rate"),
        (["monitor", "-t", "can:virtual:x", "--duration", "nan"], "argument --duration: expected a duration"),
        (["record", "-t", "can:virtual:x", "r.asc", "--duration", "-3"], "argument --duration: expected a duration"),
        (["emulate", "--can", "virtual:x", "--duration", "0"], "argument --duration: expected a duration"),
        (["emulate", "--can", "virtual:x", "--firmware-version", "1.0"], "argument --firmware-version: expected"),
        (["emulate", "--can", "virtual:x", "--firmware-version", "1.2.300"], "MAJOR.MINOR.PATCH, each 0-255"),
        (["emulate", "--can", "virtual:x", "--firmware-version", "1.2.256"], "MAJOR.MINOR.PATCH, each 0-255"),
        (["busload", "--bitrate", "1000001"], "argument --bitrate: expected a classic CAN bit rate 1-1000000"),
    ],
)
def test_out_of_range_arguments_are_refused_before_anything_opens(argv, expected, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert expected in capsys.readouterr().err


def test_monitor_shows_rates_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    import threading

    from fw_helpers import emulated_bus

    from firmware_bridge.transport import open_transport

    with emulated_bus((1,)) as (url, _):

        def unarmed_command() -> None:
            time.sleep(0.3)
            with open_transport(url) as t:
                t.send(encode("WHEEL_CMD", 1, WheelFL=1, WheelFR=1, WheelRL=1, WheelRR=1, Seq=1))

        th = threading.Thread(target=unarmed_command)
        th.start()
        assert main(["monitor", "-t", url, "--duration", "1.3"]) == 0
        th.join()
    out = capsys.readouterr().out
    assert "ERROR node 1: NOT_ARMED" in out
    rates = [int(line.split()[3]) for line in out.splitlines() if line.startswith("node  1 STATUS")]
    assert rates and 50 <= rates[0] <= 110  # 100 Hz, less whatever a loaded machine steals from the window


def test_keyboard_drive_from_a_terminal() -> None:
    import os

    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    master, slave = os.openpty()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_bridge.cli", "drive", "-t", f"uart:{emu.path}", "--speed", "0.2"],
            stdin=slave, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert "w/s forward/back" in proc.stdout.readline()
        for _ in range(10):
            os.write(master, b"w")
            time.sleep(0.1)
        os.write(master, b"x")
        assert proc.wait(10) == 0
        x, y, _ = emu.devices[0].firmware.plant.pose
        state = emu.devices[0].firmware.state
    finally:
        os.close(master)
        os.close(slave)
        emu.stop()
    assert 0.1 < x < 0.35 and abs(y) < 0.02

    assert state == choice("STATUS", "State", "IDLE"), "drive stops and disarms on exit"


TAKE_THE_TERMINAL = "import fcntl, os, signal, subprocess, sys, termios, time; fcntl.ioctl(0, termios.TIOCSCTTY, 0); "
"""The start of a session leader's code: its stdin, a pty, becomes the session's terminal, as sshd makes one."""
LATE_SHELL = (
    "p = subprocess.Popen(sys.argv[1:]); signal.signal(signal.SIGHUP, lambda *_: (time.sleep(0.3), p.send_signal(1)))"
)
"""A shell: the hangup's SIGHUP goes to it, and it sends one on to its job 0.3 s later."""


@pytest.mark.parametrize("behind_a_shell", [False, True], ids=["alone", "behind-a-shell"])
def test_a_hangup_stops_a_keyboard_drive_and_exits_129(behind_a_shell: bool) -> None:
    """The terminal's settings, restored on a terminal that had hung up, raised termios.error: a traceback and exit 1.
    Behind a shell, whose SIGHUP comes after the end of input, the loop sent 773 commands in 0.3 s meanwhile. Alone,
    its stderr is the terminal too, which takes no error line."""
    import os
    import select

    device = Device(1, "uart", time.monotonic())
    fw, commands = device.firmware, []
    real = fw._on_wheel_cmd
    fw._on_wheel_cmd = lambda frame, d, now: (commands.append(time.monotonic()), real(frame, d, now))[1]
    emu = UartPtyEmulator(device)
    emu.start()
    master, slave = os.openpty()
    cli = [sys.executable, "-m", "firmware_bridge.cli", "drive", "-t", f"uart:{emu.path}", "--speed", "0.2"]
    leader = f"{LATE_SHELL}; sys.exit(p.wait())" if behind_a_shell else "os.execv(sys.argv[1], sys.argv[1:])"
    proc = subprocess.Popen(
        [sys.executable, "-c", TAKE_THE_TERMINAL + leader, *cli], stdin=slave, stdout=slave,
        stderr=subprocess.PIPE if behind_a_shell else slave, start_new_session=True,
    )  # fmt: skip
    os.close(slave)
    try:
        shown = b""
        while b"w/s forward/back" not in shown and select.select([master], [], [], 20.0)[0]:
            shown += os.read(master, 1024)
        assert b"w/s forward/back" in shown, shown
        for _ in range(5):
            os.write(master, b"w")
            time.sleep(0.1)
        hung_up = time.monotonic()
        os.close(master)  # the ssh session drops
        code = proc.wait(10)
        err = proc.stderr.read().decode() if behind_a_shell else None
        until(lambda: fw.state != choice("STATUS", "State", "ARMED"), within=2.0)
        state, faults = fw.state, int(fw.faults)
    finally:
        proc.kill()
        emu.stop()
    assert code == 129, (code, err)
    assert err in (None, "fwbridge drive: SIGHUP\n"), err
    assert state == choice("STATUS", "State", "IDLE") and faults == 0, "stopped and disarmed, not timed out"
    after = sum(t > hung_up for t in commands)
    assert after < 60, f"{after} commands between the hangup and its SIGHUP: 50 a second, not as fast as it could"


def test_info_writes_parameters_and_refuses_bad_ones(slcan_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", "-t", slcan_url, "-n", "2", "--set", "WATCHDOG_MS=300"]) == 0
    assert any(line.split()[:3] == ["WATCHDOG_MS", "300", "ms"] for line in capsys.readouterr().out.splitlines())
    assert main(["info", "-t", slcan_url, "-n", "2", "--set", "WATCHDOG_MS=200"]) == 0


@pytest.mark.parametrize(
    ("bad", "expected"),
    [
        ("WATCHDOG_MS=3", "--set 'WATCHDOG_MS=3': expected WATCHDOG_MS 20..2000 ms, the range the firmware takes;"
         " nothing was written"),
        ("WATCHDOG=300", "--set 'WATCHDOG=300': unknown parameter 'WATCHDOG'; expected one of WATCHDOG_MS,"),
        ("X=abc", "--set 'X=abc': expected NAME=NUMBER"),
        ("WATCHDOG_MS", "--set 'WATCHDOG_MS': expected NAME=NUMBER"),
        *(  # PARAM_REQ carries a float32: cantools' own error said nothing of the range
            (f"MAX_WHEEL_SPEED={v}", "expected MAX_WHEEL_SPEED 1..80 rad/s") for v in ("inf", "nan", "1e39")
        ),
    ],
)  # fmt: skip
def test_info_checks_every_set_before_it_connects(capsys, bad: str, expected: str) -> None:
    """PID_KP=2 was written before WATCHDOG_MS=3 was refused, and the error did not say so."""
    with emulated_bus((2,)) as (url, emu):
        node = emu.devices[0].firmware
        before = dict(node.params)
        spy = Spy(url)
        assert main(["info", "-t", url, "-n", "2", "--set", "PID_KP=2", "--set", bad]) == 2
        assert expected in capsys.readouterr().err
        assert node.params == before and not [d for d in spy.drain() if d.name == "FW_VERSION_REQ"], "node touched"


def test_drive_speed_must_be_above_zero(capsys: pytest.CaptureFixture[str]) -> None:
    for speed in ("0", "-0.1", "nan", "fast"):
        with pytest.raises(SystemExit) as exit_info:
            main(["drive", "-t", "can:virtual:unused", "--pattern", "square", "--speed", speed])
        assert exit_info.value.code == 2
        assert "--speed" in (err := capsys.readouterr().err) and "expected a speed in m/s greater than 0" in err


def test_damaged_fwlog_and_images_say_what_was_expected(tmp_path: Path) -> None:
    from cobs import cobs

    from firmware_bridge.image import ImageError, load_image
    from firmware_bridge.recording import FWLOG_MAGIC, FramedLogWriter, read_fwlog

    good = tmp_path / "good.fwlog"
    writer = FramedLogWriter(good)
    writer(Frame(0x41, bytes(8), 1.0))
    writer.stop()
    record = good.read_bytes()[len(FWLOG_MAGIC) :]
    flipped = bytearray(cobs.decode(record[:-1]))
    flipped[9] ^= 1
    cases = {
        b"\x05\x01\x00": r"record 1 is not valid COBS",
        cobs.encode(b"\x01\x02\x03") + b"\x00": r"record 1 has 3 bytes, expected at least 12",
        record + cobs.encode(bytes(flipped)) + b"\x00": r"record 2 is corrupt \(CRC mismatch\)",
        record + record[:5]: r"record 2 is cut off \(5 bytes and no closing 0x00",
    }
    for body, match in cases.items():
        (tmp_path / "bad.fwlog").write_bytes(FWLOG_MAGIC + body)
        with pytest.raises(ValueError, match=match + r".*expected COBS\(timestamp"):
            list(read_fwlog(tmp_path / "bad.fwlog"))
    cut = tmp_path / "cut.fwlog"
    cut.write_bytes(FWLOG_MAGIC + record + record[:5])
    whole = len(FWLOG_MAGIC) + len(record)
    with pytest.raises(ValueError, match=rf"records before it end at byte {whole}: `truncate -s {whole}`"):
        list(read_fwlog(cut))
    cut.write_bytes(cut.read_bytes()[:whole])
    assert list(read_fwlog(cut)) == [Frame(0x41, bytes(8), 1.0)], "truncated there, the whole records read"
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(ImageError, match=r"empty \(0 bytes\); expected a .bin image starting at 0x08000000"):
        load_image(tmp_path / "empty.bin")
    (tmp_path / "nodata.hex").write_text(":020000040800F2\n:00000001FF\n")
    with pytest.raises(ImageError, match=r"no data records \(type 00\); expected an Intel HEX image"):
        load_image(tmp_path / "nodata.hex")
    (tmp_path / "short.hex").write_text(":0400000001020304FF\n")
    with pytest.raises(ImageError, match=r"short.hex:1: bad record length or checksum; expected ':' \+ byte count"):
        load_image(tmp_path / "short.hex")


def test_replay_checks_the_whole_fwlog_before_sending_anything(tmp_path: Path) -> None:
    from firmware_bridge.recording import FramedLogWriter, replay
    from firmware_bridge.transport import open_transport

    log = tmp_path / "mid.fwlog"
    writer = FramedLogWriter(log)
    for i in range(300):
        writer(Frame(0x41, bytes([i & 0xFF]) * 8, 1.0 + 0.001 * i))
    writer.stop()
    data = bytearray(log.read_bytes())
    data[len(data) * 214 // 300 + 3] ^= 0x40  # a flipped bit past record 200
    log.write_bytes(bytes(data))
    url = f"can:virtual:{bus_name('midlog')}"
    spy = Spy(url)
    with open_transport(url) as t, pytest.raises(ValueError, match=r"mid.fwlog: record 2\d\d "):
        replay(t, log, 0)
    sent = spy.frames()
    spy.close()
    assert sent == [], "a log that fails part-way sends nothing"


def refused_replay(log: Path, bus: str, capsys) -> tuple[str, list]:
    """Replay `log` onto a fresh virtual bus that must be refused (exit 2): its error text, and what reached the bus."""
    url = f"can:virtual:{bus_name(bus)}"
    spy = Spy(url)
    assert main(["replay", "-t", url, str(log), "--speed", "0"]) == 2
    sent = spy.frames()
    spy.close()
    return capsys.readouterr().err, sent


@pytest.mark.parametrize("suffix", [".asc", ".trc", ".csv", ".blf", ".log", ".asc.gz", ".trc.gz"])
def test_replay_of_a_garbage_can_log_is_an_error_naming_it(tmp_path: Path, capsys, suffix) -> None:
    """A gzipped log is named by both its suffixes: the error said "expected a python-can .gz file"."""
    log = tmp_path / f"junk{suffix}"
    log.write_bytes(b"this is not a CAN log\nnor is this line\n" + bytes(range(256)) * 2)
    err, sent = refused_replay(log, "junk", capsys)
    assert re.search(rf"{re.escape(str(log))}: (not a readable CAN log|no frames in its \d+ bytes)", err), err
    assert f"expected a python-can {suffix} file" in err and sent == []


def test_record_to_an_unwritable_path_names_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "d.fwlog").mkdir()
    for target in (tmp_path / "d.fwlog", tmp_path / "none" / "x.fwlog"):
        assert main(["record", "-t", "uart:loop://", str(target), "--duration", "0.1"]) == 2
        assert f"{target}: cannot write the recording (" in capsys.readouterr().err
    assert main(["record", "-t", "can:virtual:unused", str(tmp_path / "x.asc.gz"), "--duration", "0.1"]) == 0
    assert (tmp_path / "x.asc.gz").read_bytes()[:2] == b"\x1f\x8b", "a gzipped ASC log, which replay reads"


@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("x.xyz", "python-can has no log format .xyz"),
        ("x", "a file without a suffix: python-can picks the log format by it"),
        ("x.fwlog", "a .fwlog is the framed log of a UART recording (-t uart:PORT)"),
        ("x.txt", "python-can writes .txt but cannot read it back, so it could not be replayed"),
        ("x.mf4", "python-can reads and writes .mf4 only with asammdf, which is not installed here"),
        ("x.blf.gz", "a gzipped .blf is no log python-can writes and reads back"),
        ("x.db.gz", "a gzipped .db is no log python-can writes and reads back"),
        ("a.b.asc.gz", "python-can takes a gzipped log only as NAME.FORMAT.gz"),
    ],
)
def test_record_refuses_a_name_it_cannot_write_and_read_back_before_the_bus_opens(tmp_path, capsys, name, why):
    """Every suffix missing from python-can's reader table was said to be .txt's case ("python-can writes .xyz but
    cannot read it back"), .mf4 passed and failed on the missing asammdf (exit 1), and the name was checked only once
    the bus was open: an adapter not plugged in answered it with exit 1. The port here does not exist."""
    import can

    if name == "x.mf4" and can.io.mf4.asammdf is not None:
        pytest.skip("asammdf is installed: python-can writes and reads .mf4")
    out = tmp_path / name
    assert main(["record", "-t", "can:slcan:/dev/does-not-exist", str(out), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    from firmware_bridge.recording import can_log_formats

    named = ", ".join(f"*{fmt}" for fmt in can_log_formats())  # each one recorded and replayed whole below
    assert err.startswith(f"fwbridge record: {out}: {why}") and err.rstrip().endswith(
        f"; expected a CAN recording named {named}"
    )
    assert not out.exists()


def test_the_formats_record_takes_each_replay_whole(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """python-can's writer and reader tables give them (recording.can_log_formats), each a real recording here."""
    from firmware_bridge.recording import can_log_formats

    builtin = {".asc", ".blf", ".csv", ".db", ".log", ".trc", ".asc.gz", ".csv.gz", ".log.gz", ".trc.gz"}
    assert builtin <= set(can_log_formats())  # python-can's own, needing no plugin or extra package
    with emulated_bus((1,), tag="formats") as (url, _):
        for fmt in can_log_formats():
            log = tmp_path / f"bus{fmt}"
            assert main(["record", "-t", url, str(log), "--duration", "0.05"]) == 0
            n = int(re.search(r"recorded (\d+) frames", capsys.readouterr().out)[1])
            assert n > 0 and len(read_log(log)) == n, fmt


SILENT_FORMATS = [".asc", ".blf", ".csv", ".db", ".log", ".trc", ".asc.gz", ".csv.gz", ".log.gz", ".trc.gz", ".fwlog"]


@pytest.mark.parametrize("fmt", SILENT_FORMATS)
def test_replaying_a_silent_bus_recording_is_refused_in_every_format(tmp_path: Path, capsys, fmt: str) -> None:
    """docs/bridge.md: a log with no frames, a silent bus's recording among them, is an error and nothing is sent.
    Only a non-empty file was refused: .log and .trc record a silent bus as 0 bytes, a .fwlog as its magic line, and
    those replayed "0 frames", exit 0."""
    log = tmp_path / f"silent{fmt}"
    link = "uart:loop://" if fmt == ".fwlog" else f"can:virtual:{bus_name('silent')}"
    assert main(["record", "-t", link, str(log), "--duration", "0.2"]) == 0
    assert "recorded 0 frames" in capsys.readouterr().out
    err, sent = refused_replay(log, "silentreplay", capsys)
    assert err.startswith(f"fwbridge replay: {log}: no frames in its {log.stat().st_size} bytes, so nothing was sent")
    assert "the recording of a silent bus: nothing to replay" in err and sent == []


def test_a_log_of_only_29_bit_frames_is_refused_saying_so(tmp_path: Path, capsys) -> None:
    """Frames the wheel protocol does not use are dropped; a log of only those is no silent bus's recording."""
    import can

    log = tmp_path / "ext.log"
    with can.Logger(str(log)) as writer:
        for k in range(2):
            writer(can.Message(arbitration_id=0x18FF0001, data=bytes(8), is_extended_id=True, timestamp=1.0 + k))
    err, sent = refused_replay(log, "extreplay", capsys)
    assert f"{log}: its 2 frames are all 29-bit or error frames" in err and "silent bus" not in err and sent == []


@settings(max_examples=40, deadline=None)
@given(
    frames=st.lists(
        st.builds(
            Frame,
            st.integers(0, 0x7FF),
            st.binary(max_size=8),
            st.floats(0, 4e9, allow_nan=False, allow_infinity=False),
        ),
        max_size=5,
    )
)
def test_a_fwlog_reads_back_every_frame_it_was_given(tmp_path_factory, frames: list[Frame]) -> None:
    """Nothing is lost in a .fwlog: every id, payload (DLC 0 too) and timestamp reads back as written."""
    from firmware_bridge.recording import FramedLogWriter, read_fwlog

    log = tmp_path_factory.mktemp("roundtrip") / "r.fwlog"
    writer = FramedLogWriter(log)
    for frame in frames:
        writer(frame)
    writer.stop()
    assert list(read_fwlog(log)) == frames


def test_a_fwlog_record_shorter_than_timestamp_id_and_crc_is_refused(tmp_path: Path) -> None:
    """A record is at least 8 (timestamp) + 2 (id) + 2 (CRC) bytes: one of 11, CRC right, is damage, not a frame."""
    from cobs import cobs

    from firmware_bridge.framing import crc16
    from firmware_bridge.recording import FWLOG_MAGIC, read_fwlog

    raw = bytes(8) + b"\x41"
    (tmp_path / "short.fwlog").write_bytes(FWLOG_MAGIC + cobs.encode(raw + crc16(raw).to_bytes(2, "big")) + b"\x00")
    with pytest.raises(ValueError, match=r"record 1 has 11 bytes, expected at least 12"):
        list(read_fwlog(tmp_path / "short.fwlog"))


def test_error_frames_in_a_can_log_are_never_replayed(tmp_path: Path, capsys) -> None:
    """An error frame is the bus's report, not a frame to send: it is dropped, and a log of only those is refused.
    A .csv keeps an error frame's 11-bit id (.log and .asc read it back as 29-bit, dropped for that alone)."""
    import can

    error = can.Message(arbitration_id=0x004, is_error_frame=True, is_extended_id=False, dlc=8, timestamp=1.0)
    log = tmp_path / "errors.csv"
    with can.Logger(str(log)) as writer:
        writer(error)
        writer(can.Message(arbitration_id=0x041, data=bytes(8), is_extended_id=False, timestamp=1.1))
    assert read_log(log) == [Frame(0x041, bytes(8), 1.1)]
    only = tmp_path / "only.csv"
    with can.Logger(str(only)) as writer:
        writer(error)
    err, sent = refused_replay(only, "errreplay", capsys)
    assert f"{only}: its 1 frames are all 29-bit or error frames" in err and sent == []


def test_record_keeps_the_transports_receive_timestamps(tmp_path: Path) -> None:
    """The log keeps each frame's time of arrival on the bus, as the transport stamped it, so replay keeps the spacing
    the bus had, not the recorder's polling."""
    from firmware_bridge.recording import read_fwlog, record

    stamped = [Frame(0x41, bytes(8), 1000.0), Frame(0x51, bytes(8), 1000.25)]

    class Stamped:
        def recv(self, timeout: float) -> Frame | None:
            if stamped:
                return stamped.pop(0)
            time.sleep(timeout)
            return None

    assert record(Stamped(), tmp_path / "t.fwlog", 0.2, uart=True) == 2
    assert [f.timestamp for f in read_fwlog(tmp_path / "t.fwlog")] == [1000.0, 1000.25]


def test_replay_of_a_missing_log_or_a_directory_is_bad_input_naming_it(tmp_path: Path, capsys) -> None:
    """docs/bridge.md, Exit codes: a missing log path is bad input, exit 2, named as a log; a directory too."""
    for path in (tmp_path / "gone.fwlog", tmp_path):
        assert main(["replay", "-t", "can:virtual:unused", str(path)]) == 2
        assert capsys.readouterr().err == f"fwbridge replay: {path}: no such log file\n"


@pytest.mark.parametrize("failing", [False, True])
@pytest.mark.parametrize("name", ["secret.bin", "secret.hex", "secret.fwlog", "secret.asc"])
def test_an_unreadable_image_or_log_is_bad_input_named_as_such(
    tmp_path: Path, monkeypatch, capsys, name, failing
) -> None:
    """docs/bridge.md, Exit codes: an unreadable firmware image or log is bad input, exit 2, in one line naming what
    was expected; it was the bare errno, exit 1 ("[Errno 13] Permission denied"). Root reads a mode-000 file, so the
    opening is refused here as the kernel refuses it to another user."""
    import builtins
    import io

    from firmware_bridge.recording import FramedLogWriter

    path = tmp_path / name
    if name.endswith(".fwlog"):
        writer = FramedLogWriter(path)
        writer(Frame(0x41, bytes(8), 1.0))
        writer.stop()
    elif name.endswith(".asc"):
        with emulated_bus((1,), tag="unreadable") as (url, _):
            assert main(["record", "-t", url, str(path), "--duration", "0.1"]) == 0
    else:
        path.write_bytes(build_image((1, 0, 0)))  # a .hex too: it is never read
    real = io.open

    def refused(file, *args, **kwargs):
        if Path(file).name == name:
            if failing:  # a disk failing under the file is no bad input: the read failed, exit 1
                raise OSError(5, "Input/output error", str(file))
            raise PermissionError(13, "Permission denied", str(file))
        return real(file, *args, **kwargs)

    monkeypatch.setattr(io, "open", refused)
    monkeypatch.setattr(builtins, "open", refused)
    capsys.readouterr()
    if failing:
        cmd = ["flash", "--uart", "loop://"] if name.endswith((".bin", ".hex")) else ["replay", "-t", "can:virtual:x"]
        assert main([*cmd, str(path)]) == 1
        assert "[Errno 5] Input/output error" in capsys.readouterr().err
        return
    if name.endswith((".bin", ".hex")):
        assert main(["flash", "--uart", "loop://", str(path)]) == 2
        expected = f"fwbridge flash: {path}: cannot read the firmware file (Permission denied); expected a readable"
    else:
        assert main(["replay", "-t", f"can:virtual:{bus_name('unreadable')}", str(path)]) == 2
        expected = f"fwbridge replay: {path}: cannot read the log (Permission denied); expected a readable log file"
    err = capsys.readouterr().err
    assert err.startswith(expected) and err.count("\n") == 1, err


def test_keyboard_drive_without_a_terminal_is_refused_before_connecting(monkeypatch, capsys) -> None:
    import io

    monkeypatch.setattr(sys, "stdin", io.StringIO())
    with emulated_bus((1,), tag="notty") as (url, emu):
        spy = Spy(url)
        assert main(["drive", "-t", url]) == 2
        sent = [f for f in spy.drain() if f.name in ("CONTROL", "WHEEL_CMD", "FW_VERSION_REQ")]
        spy.close()
    assert "stdin is not one; run it in a terminal, or give --pattern" in capsys.readouterr().err
    assert sent == [], "nothing sent, the robot never armed"


def test_info_into_a_closed_pipe_ends_quietly() -> None:
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_bridge.cli", "info", "-t", f"uart:{emu.path}"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        proc.stdout.close()  # `| head` that has read its lines
        _, err = proc.communicate(timeout=20)
    finally:
        emu.stop()
    assert b"Traceback" not in err and b"BrokenPipe" not in err, err.decode()
    assert proc.returncode == 1


def test_record_with_a_bad_duration_keeps_the_existing_recording(tmp_path: Path) -> None:
    log = tmp_path / "kept.asc"
    log.write_text("an earlier recording\n")
    with pytest.raises(SystemExit):
        main(["record", "-t", "can:virtual:unused", str(log), "--duration", "nan"])
    assert log.read_text() == "an earlier recording\n"


def test_emulate_without_a_link_names_the_options_once(capsys: pytest.CaptureFixture[str]) -> None:
    """The command's name was doubled: "fwbridge emulate: emulate: expected ..."."""
    assert main(["emulate", "--duration", "1"]) == 2
    assert capsys.readouterr().err == (
        "fwbridge emulate: no link given; expected --can virtual:NAME|slcan-pty and/or --uart pty\n"
    )


def test_emulate_refuses_one_node_number_twice(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["emulate", "--can", "virtual:x", "--node", "1", "--node", "2", "--node", "1", "--duration", "1"]) == 2
    assert "--node 1 given twice: expected each node number once on a bus" in capsys.readouterr().err


def test_exit_codes_tell_bad_input_from_a_failed_link(monkeypatch, capsys, tmp_path: Path) -> None:
    """docs/bridge.md, Exit codes: 2 for bad input, 1 when the link, a robot or a flash fails, 130 on Ctrl-C."""
    from firmware_bridge import cli

    assert main(["replay", "-t", "can:virtual:x", str(tmp_path / "none.asc")]) == 2
    assert main(["info", "-t", "uart:/nonexistent/tty"]) == 1
    assert "cannot open serial port" in capsys.readouterr().err

    def interrupted(_):
        raise KeyboardInterrupt

    monkeypatch.setitem(cli.HANDLERS, "info", interrupted)
    assert main(["info", "-t", "can:virtual:x"]) == 130
    assert "fwbridge info: interrupted" in capsys.readouterr().err


def test_info_names_the_writes_made_before_the_node_refused_one(capsys, monkeypatch) -> None:
    """A node whose range is narrower than the host's table (firmware built apart from it) refuses the second: its
    OUT_OF_RANGE is no answer the host's table expects (host.answers), so the write times out, a link failure."""
    from dataclasses import replace

    from firmware_bridge.emulator import firmware
    from firmware_bridge.protocol.params import param

    def narrower(key: str | int):
        spec = param(key)
        return replace(spec, maximum=1.0) if spec.name == "PID_KI" else spec

    monkeypatch.setattr(firmware, "param", narrower)
    with emulated_bus((2,)) as (url, emu):
        assert main(["info", "-t", url, "-n", "2", "--set", "PID_KP=2", "--set", "PID_KI=3"]) == 1
        assert "answers this write of PID_KI=3.0" in (err := capsys.readouterr().err), err
        assert err.rstrip().endswith("; written before it: PID_KP=2")
        assert emu.devices[0].firmware.params["PID_KP"] == 2.0


DIRECTIONS = [(1.0, 0.0, 0.0), (0.0, 0.0, 2.0), (1.0, 1.0, 0.0)]  # forward, a turn, diagonal


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.floats(1.0, 80.0), st.floats(0.01, 100.0), st.sampled_from(DIRECTIONS))
def test_the_speed_a_refusal_suggests_is_one_the_drive_takes(cap, speed, direction) -> None:
    """The suggestion is rounded down: rounded to the nearest it once named 1.205 where 1.20483 was the most."""
    from types import SimpleNamespace

    from csmc.types import Twist2D
    from firmware_bridge.backend import default_geometry
    from firmware_bridge.cli import _check_speed

    robot = SimpleNamespace(geometry=default_geometry(), max_wheel_speed=cap, node=1)
    twist = lambda v: [Twist2D(*(v * d for d in direction))]  # noqa: E731
    try:
        _check_speed(robot, speed, "test", twist(speed))
    except ValueError as refused:
        most = float(re.search(r"at most (\d+\.\d+) for it", str(refused)).group(1))
        _check_speed(robot, most, "test", twist(most))
        assert most > 0.995 * speed * cap / max(map(abs, robot.geometry.inverse(twist(speed)[0]))) - 1e-3


def test_a_speed_that_turns_a_wheel_at_exactly_max_wheel_speed_is_taken() -> None:
    """protocol.md clamps only a wheel beyond MAX_WHEEL_SPEED, so a drive that reaches it exactly is not refused."""
    from types import SimpleNamespace

    from firmware_bridge.backend import default_geometry
    from firmware_bridge.cli import _check_speed

    robot = SimpleNamespace(geometry=default_geometry(), max_wheel_speed=25.0, node=1)
    _check_speed(robot, 0.2, "wheels", [(25.0, 0.0, 0.0, 0.0)])
    with pytest.raises(ValueError, match=r"turns a wheel at 25.0 rad/s, beyond node 1's MAX_WHEEL_SPEED 25 rad/s"):
        _check_speed(robot, 0.2, "wheels", [(0.0, 0.0, 0.0, -25.01)])


def test_emulate_refuses_several_nodes_on_a_uart_alone(capsys: pytest.CaptureFixture[str]) -> None:
    """A UART reaches one robot: `--uart pty` with two --node and no --can is bad input, exit 2, before a pty opens."""
    assert main(["emulate", "--uart", "pty", "--node", "1", "--node", "2", "--duration", "0.1"]) == 2
    assert capsys.readouterr().err == "fwbridge emulate: --uart pty emulates one node; give one --node\n"


@pytest.mark.parametrize(
    ("pattern", "speed", "top"), [("square", "3", "1.004"), ("spin", "50", "2.510"), ("wheels", "1.1", "1.004")]
)
def test_drive_refuses_a_speed_beyond_the_nodes_max_wheel_speed_before_arming(capsys, pattern, speed, top) -> None:
    """The firmware clamps the wheels: --speed 3 drove a square of 1/3 m sides, --speed 50 spun at 1/40 of 100 rad/s."""
    with emulated_bus((2,)) as (url, emu):
        spy = Spy(url)
        assert main(["drive", "-t", url, "-n", "2", "--pattern", pattern, "--speed", speed]) == 2
        err = capsys.readouterr().err
        assert f"--speed {speed}: the {pattern} drive turns a wheel at" in err and "MAX_WHEEL_SPEED 25 rad/s" in err
        assert f"expected --speed at most {top} for it" in err
        arm = choice("CONTROL", "Action", "ARM")
        assert not [d for d in spy.drain() if d.name == "CONTROL" and d.signals["Action"] == arm], "ARM was sent"
        assert emu.devices[0].firmware.state.name == "IDLE"
