"""`pds bench bridge` runs both transports between two processes (briefly: the figures are the
benchmark's, not the test's)."""

from __future__ import annotations

from pds.clients.bench.bridge import TRANSPORTS, run_bridge_benchmark


def test_the_bridge_benchmark_measures_both_transports() -> None:
    report = run_bridge_benchmark(seconds=0.3)
    rows = {row["transport"]: row for row in report["rows"]}
    assert set(rows) == set(TRANSPORTS)
    for row in rows.values():
        assert row["periods"] == 300 and row["lost_share"] < 0.5
        assert 0.0 < row["rtt_p50_us"] <= row["rtt_p99_us"] <= row["rtt_max_us"]
