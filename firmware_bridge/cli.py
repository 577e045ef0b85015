"""`fwbridge`: info, monitor, drive, record, replay, busload, emulate and flash for the STM32 wheel controllers."""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from collections import Counter
from pathlib import Path

from csmc.argtypes import bounded

TRANSPORT_HELP = "transport URL: can:INTERFACE:CHANNEL (can:socketcan:can0, can:slcan:/dev/ttyACM0) or uart:PORT"


# `drive --speed` divides the patterns by it; `replay --speed` 0 replays as fast as possible; node 0 is the broadcast
positive_speed = bounded(float, 0.0, math.inf, "a speed in m/s greater than 0, e.g. 0.2", above=True)
time_scale = bounded(float, 0.0, math.inf, "a time scale >= 0 (1 = as recorded, 0 = as fast as possible)")
node_number = bounded(int, 1, 15, "a node number 1-15 (0 is the broadcast address)")
duration = bounded(float, 0.0, math.inf, "a duration in seconds greater than 0, e.g. 10", above=True)
robot_count = bounded(int, 1, 15, "a robot count 1-15 (one node number each on a bus)")
rate = bounded(float, 0.0, math.inf, "a finite rate in Hz >= 0, e.g. 100")
bitrate = bounded(int, 1, 1_000_000, "a classic CAN bit rate 1-1000000 bit/s, e.g. 500000")


def firmware_version(text: str) -> tuple[int, int, int]:
    """MAJOR.MINOR.PATCH as the descriptor stores it, one byte each."""
    parts = text.split(".")
    if len(parts) != 3 or not all(p.isdigit() and int(p) <= 255 for p in parts):
        raise argparse.ArgumentTypeError(f"expected MAJOR.MINOR.PATCH, each 0-255 (e.g. 1.2.3), got {text!r}")
    major, minor, patch = (int(p) for p in parts)
    return major, minor, patch


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fwbridge", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)

    def link(sp: argparse.ArgumentParser, node: bool = True) -> None:
        sp.add_argument("--transport", "-t", required=True, help=TRANSPORT_HELP)
        if node:
            sp.add_argument("--node", "-n", type=node_number, default=1, help="node 1-15 (default 1)")

    s = sub.add_parser("info", help="firmware version, status and parameters of one node")
    link(s)
    s.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="write a parameter first")
    s = sub.add_parser("monitor", help="live decoded view of every frame, with rates and errors")
    link(s, node=False)
    s.add_argument("--duration", type=duration, help="stop after this many seconds, > 0 (default: until Ctrl-C)")
    s = sub.add_parser("drive", help="drive a test pattern, or a twist from the keyboard")
    link(s)
    s.add_argument("--pattern", choices=["wheels", "square", "spin"], help="test pattern (default: keyboard)")
    s.add_argument("--speed", type=positive_speed, default=0.2, help="m/s, > 0, within MAX_WHEEL_SPEED (default 0.2)")
    s.add_argument("--clear-faults", action="store_true", help="clear latched faults (TIMEOUT, ESTOP) first")
    s = sub.add_parser("record", help="record frames: python-can log by suffix for CAN, .fwlog for UART")
    link(s, node=False)
    s.add_argument("out", type=Path)
    s.add_argument("--duration", type=duration, help="stop after this many seconds, > 0 (default: until Ctrl-C)")
    s = sub.add_parser("replay", help="send the frames of a recording")
    link(s, node=False)
    s.add_argument("log", type=Path)
    s.add_argument("--speed", type=time_scale, default=1.0, help="time scale >= 0; 0 = as fast as possible")
    s.add_argument(
        "--with-commands",
        action="store_true",
        help="also send the host's commands in the log (WHEEL_CMD, CONTROL, ESTOP, ...): they drive robots",
    )
    s = sub.add_parser("busload", help="CAN bus load with worst-case bit stuffing")
    s.add_argument("--robots", type=robot_count, default=5, help="robots on the bus, 1-15 (default 5)")
    s.add_argument("--command-rate", type=rate, default=100.0, help="WHEEL_CMD Hz per robot")
    s.add_argument("--feedback-rate", type=rate, default=100.0, help="STATUS/TICKS/VEL/IMU Hz per robot")
    s.add_argument("--bitrate", type=bitrate, default=1_000_000, help="bit/s, at most 1000000 (default)")
    s = sub.add_parser("emulate", help="run emulated wheel controllers (prints the pty paths)")
    s.add_argument("--can", help="virtual:NAME (in-process bus) or slcan-pty (an SLCAN adapter on a pty)")
    s.add_argument("--uart", choices=["pty"], help="a framed UART on a pty (AN3155 bootloader on the same pty)")
    s.add_argument("--node", "-n", type=node_number, action="append", help="node 1-15, repeatable for CAN (default 1)")
    s.add_argument(
        "--firmware-version", type=firmware_version, default=(1, 0, 0), help="preloaded image's version (default 1.0.0)"
    )
    s.add_argument("--blank", action="store_true", help="start with erased flash (ROM bootloader only)")
    s.add_argument("--duration", type=duration, help="exit after this many seconds, > 0 (default: until Ctrl-C)")
    s = sub.add_parser("flash", help="flash a .bin/.hex through the ROM bootloader, verify, and check the version")
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--uart", help="serial port (a device, a pty; the uart: prefix is optional)")
    g.add_argument("--can", help="CAN bus URL (can:slcan:PORT, can:socketcan:can0; the can: prefix is optional)")
    s.add_argument(
        "--bootloader-bus",
        help="CAN: the bus URL at the ROM bootloader's bit rate (125 kbit/s on STM32), if it differs from --can",
    )
    s.add_argument(
        "--in-bootloader",
        action="store_true",
        help="CAN: the node already waits in its ROM bootloader (blank, or after a failed flash), alone on the bus",
    )
    s.add_argument("firmware", type=Path)
    s.add_argument("--node", "-n", type=node_number, default=1, help="node 1-15 (default 1)")
    s.add_argument("--reset", choices=["dtr", "rts"], help="UART: line wired to NRST (default: none, a no-op)")
    s.add_argument("--boot0", choices=["dtr", "rts"], help="UART: line wired to BOOT0 (default: none, a no-op)")
    return p


def _version(v: dict) -> str:
    return (
        f"firmware {v['FwMajor']}.{v['FwMinor']}.{v['FwPatch']}, protocol {v['ProtoMajor']}.{v['ProtoMinor']}"
        f" hash 0x{v['ProtoHash']:06X}"
    )


def settings(items: list[str]) -> list[tuple[str, float]]:
    """`--set NAME=VALUE`s, each checked against the firmware's table (the handshake's protocol hash fixes it) before
    the node is touched: a refusal after the first writes left those written and the message did not say so."""
    from firmware_bridge.protocol.params import param

    out = []
    for item in items:
        name, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = None
        if not sep or number is None:
            raise ValueError(f"--set {item!r}: expected NAME=NUMBER, e.g. WATCHDOG_MS=300")
        try:
            spec = param(name)
        except KeyError as exc:
            raise ValueError(f"--set {item!r}: {exc.args[0]}") from None
        if not spec.accepts(number):
            raise ValueError(
                f"--set {item!r}: expected {name} {spec.minimum:g}..{spec.maximum:g} {spec.unit}, the range the"
                " firmware takes; nothing was written"
            )
        out.append((name, number))
    return out


def _info(a: argparse.Namespace) -> int:
    from firmware_bridge.host import HostLink
    from firmware_bridge.protocol import label
    from firmware_bridge.protocol.params import PARAMS

    writes = settings(a.set)
    link = HostLink(a.transport)
    try:
        ver = link.handshake(a.node)
        print(f"node {a.node} on {a.transport}: {_version(ver)}")
        for k, (name, number) in enumerate(writes):
            try:
                link.write_param(a.node, name, number)
            except (ValueError, TimeoutError) as exc:
                done = ", ".join(f"{n}={v:g}" for n, v in writes[:k]) or "none"
                raise type(exc)(f"{exc}; written before it: {done}") from None
        link.wait_for(a.node, lambda v: v.status is not None, 1.0)
        st = link.view(a.node).status
        if st:
            print(
                f"state {label('STATUS', 'State', st['State'])}, faults 0x{st['Faults']:04X}, uptime {st['Uptime']} ms"
            )
        for spec in PARAMS:
            print(f"  {spec.name:16s} {link.read_param(a.node, spec.name):10.4g} {spec.unit}")
    finally:
        link.close()
    return 0


def _monitor(a: argparse.Namespace) -> int:
    from firmware_bridge.protocol import ProtocolError, decode, label
    from firmware_bridge.transport import open_transport

    counts: Counter[tuple[str, int]] = Counter()
    bad = 0
    end = None if a.duration is None else time.monotonic() + a.duration
    t_report = time.monotonic() + 1.0
    last: dict[tuple[str, int], dict] = {}
    with open_transport(a.transport) as t:
        try:
            while end is None or time.monotonic() < end:
                f = t.recv(0.05)
                if f is not None:
                    try:
                        d = decode(f)
                    except ProtocolError:
                        bad += 1
                        continue
                    counts[(d.name, d.node)] += 1
                    last[(d.name, d.node)] = d.signals
                    if d.name == "ERROR":
                        print(f"ERROR node {d.node}: {label('ERROR', 'Code', d.signals['Code'])} {d.signals}")
                if time.monotonic() >= t_report:
                    t_report += 1.0
                    for (name, node), n in sorted(counts.items(), key=lambda kv: (kv[0][1], kv[0][0])):
                        print(f"node {node:2d} {name:16s} {n:5d} Hz  {last[(name, node)]}")
                    print(f"-- undecodable {bad}, bad frames on the link {t.bad_frames()}", flush=True)
                    counts.clear()
        except KeyboardInterrupt:
            pass
    return 0


def _drive(a: argparse.Namespace) -> int:
    from csmc.types import Pose2D, Twist2D
    from firmware_bridge.backend import default_geometry
    from firmware_bridge.bridge_robot import BridgeRobot
    from firmware_bridge.host import HostLink
    from firmware_bridge.protocol import choice

    if a.pattern is None and not sys.stdin.isatty():
        raise ValueError(
            "drive without --pattern reads keys from a terminal, and stdin is not one; run it in a terminal,"
            " or give --pattern wheels|square|spin"
        )
    link = HostLink(a.transport)
    robot = BridgeRobot(f"node{a.node}", link, a.node, default_geometry(), Pose2D())  # the node's own MAX_WHEEL_SPEED
    try:
        if a.clear_faults:
            link.send("CONTROL", a.node, Action=choice("CONTROL", "Action", "CLEAR_FAULTS"))
            time.sleep(0.05)
        robot.prepare()  # reads the node's MAX_WHEEL_SPEED; arming waits until the speed is checked against it
        v = a.speed
        if a.pattern == "square":
            steps = [Twist2D(v, 0, 0), Twist2D(0, v, 0), Twist2D(-v, 0, 0), Twist2D(0, -v, 0)]
            plan = [(s, 1.0 / v) for s in steps]
        elif a.pattern == "spin":
            plan = [(Twist2D(0, 0, 2 * v), 3.0), (Twist2D(0, 0, -2 * v), 3.0)]
        elif a.pattern == "wheels":
            plan = []
            for i in range(4):
                wheels = [0.0] * 4
                wheels[i] = v / robot.geometry.wheel_radius
                plan.append((tuple(wheels), 1.0))
        else:
            plan = [(Twist2D(*twist), 0.0) for twist in _keys(v).values()]
        _check_speed(robot, v, a.pattern or "keyboard", [target for target, _ in plan])
        robot.request_arm()
        robot.confirm_armed()
        if a.pattern is None:
            return _keyboard(robot, v)
        for target, seconds in plan:
            print(f"{target} for {seconds:.1f} s", flush=True)
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                _drive_once(robot, target)
                time.sleep(0.02)
        robot.stop()
        s = robot.read()
        print(f"odometry x={s.pose.x:.3f} y={s.pose.y:.3f} theta={s.pose.theta:.3f} fault={s.fault}")
    finally:
        robot.stop()
        link.close()
    return 0


def _check_speed(robot, v: float, mode: str, targets: list) -> None:
    """Refuse, before arming, a --speed the node's MAX_WHEEL_SPEED cannot give: the firmware clamps the wheels, so
    `--speed 3` drove a square of 1/3 m sides and `--speed 50 --pattern spin` turned at a fraction of 100 rad/s."""
    from csmc.types import Twist2D

    geometry, cap = robot.geometry, robot.max_wheel_speed
    peak = max(max(map(abs, geometry.inverse(t) if isinstance(t, Twist2D) else t)) for t in targets)
    if peak > cap:
        most = math.floor(v * cap / peak * 1000) / 1000  # rounded down: the speed suggested is one the drive takes
        raise ValueError(
            f"--speed {v:g}: the {mode} drive turns a wheel at {peak:.1f} rad/s, beyond node {robot.node}'s"
            f" MAX_WHEEL_SPEED {cap:g} rad/s (wheel radius {geometry.wheel_radius:.4f} m, k = lx + ly"
            f" {geometry.k:.3f} m); expected --speed at most {most:.3f} for it"
        )


def _drive_once(robot, target) -> None:
    """One command (a Twist2D, or four wheel speeds); a fault stops the robot and ends the drive, since the robot no
    longer moves, saying whether the stop went out (on a dead link it cannot)."""
    from csmc.types import Twist2D
    from firmware_bridge.protocol.params import param

    fault = robot.read().fault
    if fault is not None:
        stopped = (
            "the stop (zero setpoints, DISARM) was sent"
            if robot.stop()
            else "the stop could not be sent, so the firmware's watchdog stops the wheels WATCHDOG_MS"
            f" ({param('WATCHDOG_MS').default:g} ms unless set) after the last setpoint"
        )
        raise RuntimeError(f"{fault}; {stopped}, and the drive ends")  # the fault names the robot, node and link
    robot.command(target) if isinstance(target, Twist2D) else robot.command_wheels(target)


def _keys(v: float) -> dict[str, tuple[float, float, float]]:
    """The keyboard's twists at --speed v: a turn at 2v rad/s, as the spin pattern."""
    return {"w": (v, 0, 0), "s": (-v, 0, 0), "a": (0, v, 0), "d": (0, -v, 0), "q": (0, 0, 2 * v), "e": (0, 0, -2 * v)}


def _keyboard(robot, v: float) -> int:
    """w/s forward/back, a/d left/right, q/e turn, space stop, x quit; each key holds for 0.3 s."""
    import select
    import termios
    import tty

    from csmc.types import Twist2D

    keys = _keys(v)
    print(_keyboard.__doc__, flush=True)
    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    tty.setcbreak(fd)
    twist, hold, reading = Twist2D(), 0.0, [sys.stdin]
    try:
        while True:
            ready, _, _ = select.select(reading, [], [], 0.02)
            if ready:
                k = sys.stdin.read(1)
                if k == "x":
                    return 0
                if not k:  # the terminal hung up: its SIGHUP (from the shell, perhaps later) ends the drive
                    reading = []
                twist, hold = Twist2D(*keys.get(k, (0, 0, 0))), time.monotonic() + 0.3
            if time.monotonic() > hold:
                twist = Twist2D()
            _drive_once(robot, twist)
    finally:
        with contextlib.suppress(termios.error):  # a terminal that hung up has no settings left to restore
            termios.tcsetattr(fd, termios.TCSADRAIN, old)


def _record(a: argparse.Namespace) -> int:
    from firmware_bridge.recording import check_can_log_name, is_fwlog, record
    from firmware_bridge.transport import open_transport, parse_url

    uart = parse_url(a.transport).scheme == "uart"
    if uart and not is_fwlog(a.out):
        raise ValueError(f"{a.out}: a UART recording is a framed log; expected a .fwlog file name")
    if not uart:
        check_can_log_name(a.out)  # before the bus opens: a name refused is bad input whatever the adapter does
    with open_transport(a.transport) as t:
        n = record(t, a.out, a.duration, uart)
    print(f"recorded {n} frames to {a.out}")
    return 0


def _replay(a: argparse.Namespace) -> int:
    from firmware_bridge.recording import replay
    from firmware_bridge.transport import open_transport

    with open_transport(a.transport) as t:
        n, skipped = replay(t, a.log, a.speed, a.with_commands)
    left_out = f"; left out {skipped} host commands (--with-commands sends them)" if skipped else ""
    print(f"replayed {n} frames from {a.log}{left_out}")
    return 0


def _busload(a: argparse.Namespace) -> int:
    from firmware_bridge.busload import bus_load

    b = bus_load(a.robots, a.command_rate, a.feedback_rate, a.bitrate)
    print(
        f"{a.robots} robots, WHEEL_CMD {a.command_rate:g} Hz, feedback {a.feedback_rate:g} Hz at {a.bitrate} bit/s:"
        f" {b.frames_per_second:.0f} frames/s, {b.bits_per_second:.0f} bit/s worst case = {b.load * 100:.1f}% load"
    )
    return 0


def _emulate(a: argparse.Namespace) -> int:
    from firmware_bridge.emulator.device import Device
    from firmware_bridge.emulator.links import CanEmulator, SlcanPtyEmulator, UartPtyEmulator

    if not a.can and not a.uart:
        raise ValueError("no link given; expected --can virtual:NAME|slcan-pty and/or --uart pty")
    nodes = a.node or [1]
    twice = sorted(n for n, c in Counter(nodes).items() if c > 1)
    if twice:
        raise ValueError(f"--node {', '.join(map(str, twice))} given twice: expected each node number once on a bus")
    fw = None if a.blank else a.firmware_version
    now = time.monotonic()
    links = []
    if a.can == "slcan-pty":
        links.append(SlcanPtyEmulator([Device(n, "can", now, fw) for n in nodes]))
        print(f"slcan {links[-1].path}  (python-can: can:slcan:{links[-1].path}?sleep_after_open=0)", flush=True)
    elif a.can:
        if not a.can.startswith("virtual:"):
            raise ValueError(f"--can {a.can!r}: expected virtual:NAME or slcan-pty")
        links.append(CanEmulator([Device(n, "can", now, fw) for n in nodes], f"can:{a.can}"))
        print(f"virtual bus {a.can} (in this process only; use slcan-pty to reach another process)", flush=True)
    if a.uart:
        if len(nodes) > 1 and not a.can:
            raise ValueError("--uart pty emulates one node; give one --node")
        links.append(UartPtyEmulator(Device(nodes[0], "uart", now, fw)))
        print(f"uart {links[-1].path}", flush=True)
    for link in links:
        link.start()
    end = None if a.duration is None else time.monotonic() + a.duration
    try:
        while end is None or time.monotonic() < end:
            time.sleep(0.1)
            for link in links:
                if link.error is not None:
                    raise RuntimeError(f"{link.name} failed: {link.error}")
    except KeyboardInterrupt:
        pass
    finally:
        for link in links:
            link.stop()
    return 0


def _can_url(option: str, text: str) -> str:
    """A CAN bus URL with its optional can: prefix, checked before anything is sent to a node."""
    from firmware_bridge.transport import parse_url

    url = text if text.startswith("can:") else f"can:{text}"
    try:
        parse_url(url)
    except ValueError:
        raise ValueError(
            f"{option} {text!r}: expected a CAN bus URL, [can:]INTERFACE:CHANNEL (e.g. slcan:/dev/ttyACM0,"
            " socketcan:can0, virtual:lab)"
        ) from None
    return url


def _flash(a: argparse.Namespace) -> int:
    from firmware_bridge.image import load_image

    wrong = (
        [o for o, v in (("--bootloader-bus", a.bootloader_bus), ("--in-bootloader", a.in_bootloader)) if v]
        if a.uart
        else [o for o, v in (("--reset", a.reset), ("--boot0", a.boot0)) if v]
    )
    if wrong:
        raise ValueError(f"{', '.join(wrong)}: expected only with {'--can' if a.uart else '--uart'}")
    if a.can:
        url = _can_url("--can", a.can)
        boot_url = None if a.bootloader_bus is None else _can_url("--bootloader-bus", a.bootloader_bus)
    address, data = load_image(a.firmware)
    if a.uart:
        from firmware_bridge.flash.uart import flash_uart

        port = a.uart.removeprefix("uart:")  # as the transport URLs spell it, where --can's can: is optional
        result = flash_uart(port, address, data, a.node, a.reset, a.boot0)
    else:
        from firmware_bridge.flash.can import flash_can

        result = flash_can(url, address, data, a.node, boot_url, a.in_bootloader)
    print(
        f"flashed {result.size} bytes at 0x{result.address:08X} ({len(result.pages)} pages), verified;"
        f" node {a.node} runs {_version(result.version)}"
    )
    return 0


HANDLERS = {
    "info": _info, "monitor": _monitor, "drive": _drive, "record": _record, "replay": _replay,
    "busload": _busload, "emulate": _emulate, "flash": _flash,
}  # fmt: skip


def _error(cmd: str, what: object) -> None:
    """The one line on stderr; a terminal that hung up (SIGHUP) takes none, and the exit code must still say why."""
    with contextlib.suppress(OSError):
        print(f"fwbridge {cmd}: {what}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    from csmc.termination import exit_code, interrupt_on_termination, reader_gone  # the rest when asked: seconds

    args = _parser().parse_args(argv)
    try:
        with interrupt_on_termination():
            code = HANDLERS[args.cmd](args)
            sys.stdout.flush()
        return code
    except BrokenPipeError as e:
        if not reader_gone():
            _error(args.cmd, e)  # the link's, not stdout's
        return 1
    except (ValueError, FileNotFoundError) as e:  # bad input: the command line, or a file or URL it names
        _error(args.cmd, e)
        return 2
    except (OSError, RuntimeError) as e:  # the link, robot or flash failed (HandshakeError, FlashError, timeouts)
        _error(args.cmd, e)
        return 1
    except KeyboardInterrupt as stop:
        _error(args.cmd, str(stop) or "interrupted")  # Terminated names its signal; FlashInterrupted says what to do
        return exit_code(stop)


if __name__ == "__main__":
    sys.exit(main())
