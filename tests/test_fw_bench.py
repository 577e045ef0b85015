"""The bridge benchmark figures meet their targets (generous sample sizes; the margins are large)."""

from __future__ import annotations

import bench_bridge


def test_uart_framing_rate_and_virtual_round_trip_meet_targets() -> None:
    assert bench_bridge.uart_frames_per_second(20_000) >= 50_000
    median, _ = bench_bridge.round_trip_ms(60)
    assert median <= 2.0
