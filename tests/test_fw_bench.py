"""The bridge benchmark measures what it says it does; its speed targets are checked by `tools/bench.py bridge`."""

from __future__ import annotations

import itertools

import bench_bridge
import pytest

from firmware_bridge.emulator.links import CanEmulator


def test_the_framing_rate_counts_only_frames_that_decode(monkeypatch: pytest.MonkeyPatch) -> None:
    real = bench_bridge.encode_frame
    sent = itertools.count()
    monkeypatch.setattr(bench_bridge, "encode_frame", lambda f: real(f)[:-2] + b"\x00" if next(sent) % 3 else real(f))
    with pytest.raises(RuntimeError, match=r"decoded 34 of 100 frames"):
        bench_bridge.uart_frames_per_second(100)


def test_the_round_trip_times_real_answers_and_refuses_silence(monkeypatch: pytest.MonkeyPatch) -> None:
    median, p95 = bench_bridge.round_trip_ms(20)
    assert 0 < median <= p95
    monkeypatch.setattr(CanEmulator, "start", lambda self: None)  # no firmware answers on the bus
    with pytest.raises(RuntimeError, match="no FW_VERSION from the emulator"):
        bench_bridge.round_trip_ms(3)
