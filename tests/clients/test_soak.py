"""`pds soak`: its figures from samples, and a short run of the command end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pds.clients.bench.soak import growth_mb_per_10_min, rss_mb
from tests.conftest import run_pds


def test_growth_is_the_least_squares_slope_per_10_minutes() -> None:
    times = [60.0 * i for i in range(11)]
    assert growth_mb_per_10_min(times, [100.0 + 0.5 * i for i in range(11)]) == pytest.approx(5.0)
    assert growth_mb_per_10_min(times, [100.0] * 11) == pytest.approx(0.0)
    assert growth_mb_per_10_min([0.0], [100.0]) == 0.0


def test_rss_of_a_process_that_is_gone_is_none() -> None:
    assert rss_mb(2**22 + 12345) is None


@pytest.mark.slow
def test_a_short_soak_runs_the_deployment_and_reports_every_process(tmp_path: Path) -> None:
    out, record = tmp_path / "soak.json", tmp_path / "benchmarks.md"
    result = run_pds("soak", "--minutes", "0.25", "--record", str(record), "--out", str(out))
    assert result.returncode in (0, 1), result.stderr  # 1: a target not met, on this machine
    report = json.loads(out.read_text())
    assert report["errors"] == 0, report["errors_by_kind"]
    assert set(report["memory"]) == {"controller", "viz", "api"}
    assert report["state_frames"] > 0 and report["requests"] > 100
    assert all(sample["rss_mb"]["controller"] > 50 for sample in report["samples"])
    assert "## `pds soak --minutes 0.25`" in record.read_text()
