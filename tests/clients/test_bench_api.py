"""`pds bench api` end to end, briefly: 2 REST clients and 2 stream subscribers on a `pds up`
of its own for 2 s (the figures are the benchmark's, not the test's), and against an API that
is not there, which it reports as errors and fails."""

from __future__ import annotations

import json
from pathlib import Path

from tests.conftest import free_port, run_pds


def test_the_api_benchmark_measures_a_level_on_a_deployment_of_its_own(tmp_path: Path) -> None:
    out = tmp_path / "api.json"
    done = run_pds(
        "bench",
        "api",
        "--clients",
        "2",
        "--seconds",
        "2",
        "--no-record",
        "--out",
        str(out),
        timeout=240.0,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(out.read_text())
    (level,) = report["levels"]
    assert level["clients"] == 2 and level["errors"] == 0, level
    assert level["requests_per_s"] > 0 and level["rest_p50_ms"] <= level["rest_p99_ms"]
    assert level["healthz_p50_ms"] is not None
    assert level["stream_msgs_per_s_min"] > 0 and level["recovery_s"] is not None
    assert "| clients | requests_per_s |" in done.stdout


def test_the_api_benchmark_reports_errors_when_the_api_is_down(tmp_path: Path) -> None:
    out = tmp_path / "api.json"
    done = run_pds(
        "bench",
        "api",
        "--url",
        f"http://127.0.0.1:{free_port()}",
        "--clients",
        "2",
        "--seconds",
        "1",
        "--no-record",
        "--out",
        str(out),
        timeout=120.0,
    )
    assert done.returncode == 1, done.stdout + done.stderr
    (level,) = json.loads(out.read_text())["levels"]
    assert level["errors"] > 0 and level["requests_per_s"] == 0
    assert any(kind.startswith("GET status") for kind in level["errors_by_kind"])
    assert any(kind.startswith("stream") for kind in level["errors_by_kind"])
    assert level["recovery_s"] is None
