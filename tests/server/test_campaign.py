"""`pds sweep`: seeded scenarios, parallel workers and Ray, the campaign's verdict, which must
fail when a passive-DS run fails or a negative control goes unflagged."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pds.server.runtime.campaign import run_campaign, run_scenario, summarize
from pds.server.runtime.campaign_scenarios import BASELINE, BYPASSED, PASSIVE_DS, scenario
from tests.conftest import HAVE_SHARED_DATA, SHARED_DATA, needs_shared_data

SEED = 0


def _first_of_each_kind(count: int = 300) -> dict[str, int]:
    """The first scenario index of each family and controller (drawing them runs nothing)."""
    first: dict[str, int] = {}
    for index in range(count):
        drawn = scenario(index, SEED, SHARED_DATA)
        key = drawn.controller if drawn.negative_control else drawn.family
        first.setdefault(key, index)
        if drawn.changes:
            first.setdefault("with_changes", index)
    return first


def _sweep(*arguments: str) -> subprocess.CompletedProcess[str]:
    """`pds sweep` over the first 300 scenarios of SEED, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "pds.clients.cli", "sweep", "--scenarios", "300", *arguments],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )


def test_scenarios_are_seeded_data() -> None:
    a, b = scenario(17, SEED, SHARED_DATA), scenario(17, SEED, SHARED_DATA)
    assert a == b
    assert scenario(17, SEED + 1, SHARED_DATA) != a
    assert json.loads(json.dumps(a.as_json())) == a.as_json()
    kinds = _first_of_each_kind()
    assert {
        BASELINE,
        BYPASSED,
        "linear_conservative",
        "linear_rotational",
        "lpv",
        "modulated",
    } <= set(kinds)
    assert "with_changes" in kinds
    if HAVE_SHARED_DATA:
        assert any(key.startswith("public:") for key in kinds)


def test_a_campaign_in_worker_processes_passes_and_flags_its_negative_controls(
    tmp_path: Path,
) -> None:
    kinds = _first_of_each_kind()
    only = sorted(set(kinds.values()))
    out = tmp_path / "campaign"
    result = _sweep(
        *("--only", ",".join(map(str, only)), "--seconds", "5", "--workers", "2"),
        *("--public-models", str(SHARED_DATA), "--out", str(out)),
    )
    assert result.returncode == 0, result.stderr
    assert "the verdict holds" in result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["verdict"] is True
    assert summary["scenarios"] == len(only)
    assert summary["negative_controls"][BASELINE] == {"runs": 1, "flagged": 1}
    assert summary["negative_controls"][BYPASSED] == {"runs": 1, "flagged": 1}
    assert summary["passive_ds_passed"] == summary["passive_ds_runs"] == len(only) - 2
    assert summary["with_changes"] >= 1
    table = pq.read_table(out / "runs.parquet").to_pylist()
    assert sorted(row["index"] for row in table) == only
    for row in table:
        assert row["error"] == ""
        assert row["passive"] is (not row["negative_control"]), row["verdict_reasons"]
        assert json.loads(row["scenario_json"])["index"] == row["index"]
    assert (out / "campaign.png").stat().st_size > 10_000
    assert "Verdict: holds" in (out / "summary.md").read_text()


def test_the_campaign_verdict_fails_on_a_generating_run_and_on_an_unflagged_control() -> None:
    kinds = _first_of_each_kind()
    bypassed = scenario(kinds[BYPASSED], SEED, SHARED_DATA, seconds=5.0)
    honest = scenario(kinds["linear_conservative"], SEED, SHARED_DATA, seconds=3.0)
    # Labelled as a passive-DS run, the bypassed controller is a failing one; labelled as a
    # negative control, an honest run is one the campaign did not flag.
    relabelled = [
        dataclasses.replace(bypassed, controller=PASSIVE_DS),
        dataclasses.replace(honest, controller=BASELINE),
    ]
    rows, wall_time = run_campaign(relabelled, workers=1)
    summary = summarize(rows, wall_time, "1 process")
    assert summary["verdict"] is False
    assert summary["passive_ds_failing"] == [bypassed.index]
    assert summary["negative_controls_missed"] == [honest.index]


def test_a_scenario_that_cannot_run_is_an_error_row_not_a_crash() -> None:
    broken = dataclasses.replace(
        scenario(0, SEED, None), task={"name": "broken", "ds": {"type": "linear"}}
    )
    row = run_scenario(broken)
    assert "ds" in row["error"]
    summary = summarize([row], 1.0, "1 process")
    assert summary["verdict"] is False and summary["errors"][0]["index"] == 0


def test_the_same_scenarios_run_on_a_local_ray_instance(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    kinds = _first_of_each_kind()
    only = [kinds["linear_rotational"], kinds[BASELINE]]
    out = tmp_path / "ray"
    result = _sweep(
        *("--only", ",".join(map(str, only)), "--seconds", "4", "--ray", "local"),
        *("--out", str(out)),
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["workers"] == "Ray at local"
    assert summary["verdict"] is True
    assert summary["negative_controls"][BASELINE] == {"runs": 1, "flagged": 1}


def _children(pid: int) -> set[int]:
    found: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        found |= {int(child) for child in (task / "children").read_text().split()}
    return found


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.split(") ")[-1][0] != "Z"  # a zombie has exited


def test_sigterm_stops_the_workers_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "stopped"
    sweep = subprocess.Popen(
        [
            *(sys.executable, "-m", "pds.clients.cli", "sweep", "--scenarios", "50"),
            *("--workers", "2", "--out", str(out), "--public-models", str(tmp_path)),
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert sweep.stderr is not None
        first = sweep.stderr.readline()  # "pds sweep: 50 scenarios on 2 worker processes"
        assert "50 scenarios" in first, first
        workers: set[int] = set()
        deadline = time.monotonic() + 60
        while len(workers) < 2 and time.monotonic() < deadline:
            workers = _children(sweep.pid)
            time.sleep(0.2)
        assert len(workers) >= 2, "the pool never started"
        sweep.send_signal(signal.SIGTERM)
        _, errors = sweep.communicate(timeout=60)
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait()
    assert sweep.returncode != 0
    assert "stopped by signal 15; nothing written" in errors
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in workers)
    assert not out.exists()


@needs_shared_data
@pytest.mark.parametrize(
    ("index", "what"),
    [
        (
            316,
            "f_R cut by an emptying tank faster than the torque-rate bound lets the torque follow",
        ),
        (212, "a switch whose new schedule lowers λ_1 at its first tick, into a nearly full tank"),
        (902, "a refund at a gain change, where the log's row holds the new λ_1"),
    ],
)
def test_what_the_first_1000_scenario_campaign_found_stays_fixed(index: int, what: str) -> None:
    """Runs of seed 0 that failed the campaign's verdict before their fix (docs/campaign)."""
    row = run_scenario(scenario(index, SEED, SHARED_DATA))
    assert row["error"] == "", row["error"]
    assert row["passive"] and row["independent_passive"], f"{what}: {row['verdict_reasons']}"
    assert row["tank_deficit_J"] == 0.0
    assert row["max_tank_difference_J"] < 1e-9


LEARNED = Path(__file__).resolve().parents[2] / "examples" / "learned"


def test_learned_models_are_a_family_of_their_own_that_leaves_the_others_as_they_were() -> None:
    """`pds sweep` draws pds's own learned tasks (examples/learned) as the "learned" family:
    about 15 % of the passive-DS scenarios, from a generator of their own, so that every other
    scenario is what it was without them. Two of them, one pushed, run passively."""
    found: dict[str, list[int]] = {}
    for index in range(120):
        with_learned = scenario(index, SEED, SHARED_DATA, 3.0, LEARNED)
        if with_learned.family.startswith("learned:"):
            found.setdefault(with_learned.family, []).append(index)
            assert with_learned.controller == PASSIVE_DS and with_learned.changes == []
        else:
            assert with_learned == scenario(index, SEED, SHARED_DATA, 3.0)
    learned = [index for indices in found.values() for index in indices]
    assert 8 <= len(learned) <= 30, found
    assert {family.split("-")[-1] for family in found} == {"lpvds.yaml", "seds.yaml", "lmds.yaml"}
    pushed = [i for i in learned if scenario(i, SEED, None, 3.0, LEARNED).perturbation["profiles"]]
    for index in (learned[0], pushed[0]):
        row = run_scenario(scenario(index, SEED, None, 3.0, LEARNED))
        assert row["error"] == "", row["error"]
        assert row["passive"] and row["independent_passive"], row["verdict_reasons"]
