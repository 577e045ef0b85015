"""`fwbridge` end to end: busload figures, and info/drive/record/replay/flash against emulators on ptys."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_bridge.busload import bus_load, frame_bits
from firmware_bridge.cli import main
from firmware_bridge.emulator.device import Device
from firmware_bridge.emulator.links import UartPtyEmulator
from firmware_bridge.image import build_image
from firmware_bridge.protocol import Frame, decode
from firmware_bridge.recording import read_log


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


def test_record_and_replay_a_can_log(slcan_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "bus.asc"
    assert main(["record", "-t", slcan_url, str(log), "--duration", "0.5"]) == 0
    frames = list(read_log(log))
    assert len(frames) > 150 and {decode(f).name for f in frames} >= {"STATUS", "IMU"}
    assert main(["replay", "-t", slcan_url, str(log), "--speed", "0"]) == 0
    assert f"replayed {len(frames)} frames" in capsys.readouterr().out


def test_uart_record_is_a_framed_log_and_flash_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    emu = UartPtyEmulator(Device(1, "uart", time.monotonic()))
    emu.start()
    try:
        assert main(["record", "-t", f"uart:{emu.path}", str(tmp_path / "u.asc"), "--duration", "0.1"]) == 1
        assert "expected a .fwlog" in capsys.readouterr().err
        assert main(["record", "-t", f"uart:{emu.path}", str(tmp_path / "u.fwlog"), "--duration", "0.3"]) == 0
        frames = list(read_log(tmp_path / "u.fwlog"))
        assert len(frames) > 50 and all(decode(f).node == 1 for f in frames)
        assert frames[-1].timestamp > frames[0].timestamp
        fw = tmp_path / "fw.bin"
        fw.write_bytes(build_image((3, 1, 4), size=2500))
        assert main(["flash", "--uart", emu.path, str(fw)]) == 0
        assert "verified; node 1 runs firmware 3.1.4" in capsys.readouterr().out
    finally:
        emu.stop()


def test_bad_input_is_a_clear_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["info", "-t", "bogus"]) == 1
    assert "expected can:INTERFACE:CHANNEL" in capsys.readouterr().err
    assert main(["flash", "--can", "virtual:x", str(tmp_path / "none.bin")]) == 1
    assert "no such firmware file" in capsys.readouterr().err
    assert main(["emulate", "--can", "virtual:x", "--firmware-version", "1.0", "--duration", "0"]) == 1
    assert "expected MAJOR.MINOR.PATCH" in capsys.readouterr().err


def test_monitor_shows_rates_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    import threading

    from fw_helpers import emulated_bus

    from firmware_bridge.protocol import encode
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
    from firmware_bridge.protocol import choice

    assert state == choice("STATUS", "State", "IDLE"), "drive stops and disarms on exit"


def test_info_writes_parameters_and_refuses_bad_ones(slcan_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", "-t", slcan_url, "-n", "2", "--set", "WATCHDOG_MS=300"]) == 0
    assert any(line.split()[:3] == ["WATCHDOG_MS", "300", "ms"] for line in capsys.readouterr().out.splitlines())
    assert main(["info", "-t", slcan_url, "-n", "2", "--set", "WATCHDOG_MS=5"]) == 1
    assert "refused WATCHDOG_MS=5.0: OUT_OF_RANGE (expected 20..2000 ms)" in capsys.readouterr().err
    assert main(["info", "-t", slcan_url, "-n", "2", "--set", "NOPE=1"]) == 1
    assert "unknown parameter 'NOPE'" in capsys.readouterr().err
    assert main(["info", "-t", slcan_url, "-n", "2", "--set", "WATCHDOG_MS"]) == 1
    assert "expected NAME=NUMBER" in capsys.readouterr().err
    assert main(["info", "-t", slcan_url, "-n", "2", "--set", "WATCHDOG_MS=200"]) == 0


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
    }
    for body, match in cases.items():
        (tmp_path / "bad.fwlog").write_bytes(FWLOG_MAGIC + body)
        with pytest.raises(ValueError, match=match + r".*expected COBS\(timestamp"):
            list(read_fwlog(tmp_path / "bad.fwlog"))
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(ImageError, match=r"empty \(0 bytes\); expected a .bin image starting at 0x08000000"):
        load_image(tmp_path / "empty.bin")
    (tmp_path / "nodata.hex").write_text(":020000040800F2\n:00000001FF\n")
    with pytest.raises(ImageError, match=r"no data records \(type 00\); expected an Intel HEX image"):
        load_image(tmp_path / "nodata.hex")
    (tmp_path / "short.hex").write_text(":0400000001020304FF\n")
    with pytest.raises(ImageError, match=r"short.hex:1: bad record length or checksum; expected ':' \+ byte count"):
        load_image(tmp_path / "short.hex")
