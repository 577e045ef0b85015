"""Benchmarks of issue 5 (`python tools/bench.py bridge`): UART framing rate, virtual-bus round trip, bus load."""

from __future__ import annotations

import statistics
import time

from firmware_bridge.busload import bus_load
from firmware_bridge.emulator.device import Device
from firmware_bridge.emulator.links import CanEmulator
from firmware_bridge.framing import FrameDecoder, encode_frame
from firmware_bridge.protocol import decode, encode
from firmware_bridge.transport import open_transport


def uart_frames_per_second(n: int = 100_000) -> float:
    """Encode n 8-byte frames (COBS + CRC16) and decode them again, one write per frame as a UART driver would."""
    frame = encode("WHEEL_CMD", 1, WheelFL=1.0, WheelFR=-2.0, WheelRL=3.0, WheelRR=-4.0, Seq=9)
    dec = FrameDecoder()
    t0 = time.perf_counter()
    for _ in range(n):
        dec.feed(encode_frame(frame))
    dt = time.perf_counter() - t0
    if dec.stats.frames != n:
        raise RuntimeError(f"decoded {dec.stats.frames} of {n} frames")
    return n / dt


def round_trip_ms(samples: int = 300) -> tuple[float, float]:
    """Host FW_VERSION_REQ -> emulated node -> FW_VERSION on a python-can virtual bus: (median, p95) in ms."""
    url = f"can:virtual:bench-{time.monotonic_ns()}"
    emu = CanEmulator([Device(1, "can", time.monotonic())], url)
    emu.start()
    host = open_transport(url)
    req = encode("FW_VERSION_REQ", 1)
    times = []
    try:
        for _ in range(samples):
            while host.recv(0) is not None:
                pass
            t0 = time.perf_counter()
            host.send(req)
            while True:
                f = host.recv(0.5)
                if f is None:
                    raise RuntimeError("no FW_VERSION from the emulator")
                if decode(f).name == "FW_VERSION":
                    break
            times.append((time.perf_counter() - t0) * 1000)
            time.sleep(0.002)
    finally:
        host.close()
        emu.stop()
    times.sort()
    return statistics.median(times), times[int(0.95 * len(times)) - 1]


def run() -> dict[str, dict]:
    rate = uart_frames_per_second()
    median, p95 = round_trip_ms()
    load = bus_load(5, 100, 100, 1_000_000)
    return {
        "uart_encode_decode": {
            "value": rate, "unit": "frames/s", "target": ">= 50000",
            "note": "8-byte WHEEL_CMD, COBS + CRC16-CCITT, encode then decode, one frame per feed()",
        },
        "virtual_round_trip_median": {
            "value": median, "unit": "ms", "target": "<= 2",
            "note": f"FW_VERSION_REQ -> emulator -> FW_VERSION on python-can virtual; p95 {p95:.2f} ms",
        },
        "bus_load_5_robots": {
            "value": load.load * 100, "unit": "%", "target": "<= 40",
            "note": f"1 Mbit/s, WHEEL_CMD 100 Hz + STATUS/TICKS/VEL/IMU 100 Hz per robot, heartbeat 10 Hz,"
            f" version 1 Hz; worst-case stuffing; {load.frames_per_second:.0f} frames/s",
        },
    }  # fmt: skip


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
