"""`pds bench bridge` runs the transports between two processes (UDP with and without the
bridge's tag, Zenoh), and `pds bench bridge-loop` the bridged closed loop, authenticated and not,
against the in-process one (briefly: the figures are the benchmark's, not the test's)."""

from __future__ import annotations

import pytest

from pds.clients.bench.bridge import TRANSPORTS, run_bridge_benchmark
from pds.clients.bench.bridge_loop import run_bridge_auth_benchmark, run_bridge_loop_benchmark


def test_the_bridge_benchmark_measures_every_transport_and_the_tags_cost() -> None:
    report = run_bridge_benchmark(seconds=0.4, rounds=1, paced_samples=50)
    rows = {row["transport"]: row for row in report["rows"]}
    assert set(rows) == set(TRANSPORTS) == {"udp", "udp-hmac", "zenoh"}
    for row in rows.values():
        assert row["periods"] == 400 and row["lost_share"] < 0.5
        assert 0.0 < row["rtt_p50_us"] <= row["rtt_p99_us"] <= row["rtt_max_us"]
    for costs in report["seal_open_us"].values():
        assert costs["without_tag"]["p50"] > 0.0 and costs["with_tag"]["p50"] > 0.0


def test_the_bridge_loop_benchmark_runs_in_process_and_bridged() -> None:
    report = run_bridge_loop_benchmark(seconds=1.0, kill_repeats=1)
    local, authenticated, unauthenticated, impaired = report["rows"]
    assert local["run"] == "in process (lockstep)" and local["passive"] is True
    assert "--no-bridge-auth" in unauthenticated["run"]
    for row in (authenticated, unauthenticated, impaired):
        assert 0.0 < row["rtt_p50_us"] <= row["rtt_p99_us"] <= row["rtt_max_us"]
        assert row["max_deviation_mm"] >= 0.0 and isinstance(row["passive"], bool)
    kills = report["kills"]
    assert 0.0 < kills["controller_killed"]["hold_after_kill_ms"][0] < 50.0
    # At 5 ms a stall of a loaded 2-core machine can hold the controller before each attempt
    # at the driver's kill: the bench then counts it, with no figure to give.
    driver_killed = kills["driver_killed"]
    if driver_killed["ticks"] is None:
        assert driver_killed["held_before_the_kill"] == 1
    else:
        assert 0.0 < driver_killed["ticks"][0] < 50.0


def test_the_bridge_auth_benchmark_alternates_the_two_modes() -> None:
    report = run_bridge_auth_benchmark(seconds=1.0, pairs=1)
    assert [row["run"] for row in report["rows"]] == ["1, authenticated", "1, --no-bridge-auth"]
    assert [median["mode"] for median in report["medians"]] == [
        "authenticated",
        "--no-bridge-auth",
        "authenticated − --no-bridge-auth, median of the pairs",
    ]
    authenticated, unauthenticated, difference = report["medians"]
    assert difference["rtt_p50_us"] == pytest.approx(
        authenticated["rtt_p50_us"] - unauthenticated["rtt_p50_us"]
    )
    for row in report["rows"]:
        assert 0.0 < row["rtt_p50_us"] <= row["rtt_p99_us"]
        assert 0.0 < row["controller_p50_us"] <= row["controller_p99_us"]
