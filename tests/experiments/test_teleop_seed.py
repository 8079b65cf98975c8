"""The seed's teleoperation experiment: the traditional architecture keeps the offset and CSL
removes it at 0.4 s round trip; the channel stays passive under jitter, loss and congestion
while tracking converges, and the negative control is caught; force reflection at a wall; the
command's outputs and the committed results."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pds.server.experiments import teleop_seed as setup
from tests.conftest import REPO_ROOT

COMMITTED = REPO_ROOT / "docs" / "teleop"


def _never_negative(record: setup.Run) -> bool:
    return bool(min(record.energy.min(), record.master_view.min(), record.slave_view.min()) >= 0.0)


def test_the_traditional_architecture_keeps_the_offset_and_csl_removes_it() -> None:
    traditional, csl = (setup.run(s) for s in setup.seed_scenarios(seconds=12.0))
    assert traditional.scenario.network.delay_s == 0.2 and traditional.slave[0] == 0.8
    old, new = setup.figures(traditional), setup.figures(csl)
    assert old["final_coordination_error"] > 0.75  # the 0.8 stays
    assert new["final_coordination_error"] < 1e-3
    assert new["settled_after_s"] is not None and new["settled_after_s"] < 10.0
    assert abs(csl.master[-1] - 1.0) < 1e-3  # the master reached its step
    assert _never_negative(traditional) and _never_negative(csl)


@pytest.mark.parametrize(("delay", "loss", "seed"), [(0.5, 0.2, 3), (0.2, 0.1, 4), (0.05, 0.05, 5)])
def test_under_jitter_and_loss_the_channel_stays_passive_and_tracking_converges(
    delay: float, loss: float, seed: int
) -> None:
    network = setup.Network(delay_s=delay, jitter_s=setup.JITTER_SHARE * delay, loss=loss)
    record = setup.run(setup.Scenario("sweep", setup.CSL_LAMBDA, network, 10.0, seed=seed))
    figures = setup.figures(record)
    assert record.forward_link.dropped > 0 if loss else True
    assert _never_negative(record)
    assert figures["final_coordination_error"] < 1e-3


def test_zero_substitution_is_passive_but_loses_the_position() -> None:
    """Measured against hold: with CSL's r = q̇ + λq, zeros in most periods (reordering makes
    gaps) are a position error."""
    network = setup.Network(delay_s=0.2, jitter_s=0.04, loss=0.1)
    zero = setup.run(
        setup.Scenario("zero", setup.CSL_LAMBDA, network, 10.0, gap=setup.GapPolicy.ZERO)
    )
    assert _never_negative(zero)
    assert setup.figures(zero)["final_coordination_error"] > 0.1


def test_congestion_without_the_bound_makes_energy_and_with_it_does_not() -> None:
    bounded, unbounded = (setup.run(s) for s in setup.congestion_scenarios())
    assert unbounded.energy.min() < -1.0
    assert unbounded.master_view.min() < -1.0 and unbounded.slave_view.min() < -1.0
    assert _never_negative(bounded)
    assert setup.figures(bounded)["final_coordination_error"] < 1e-3


@pytest.mark.parametrize(("delay", "loss"), [(0.2, 0.0), (0.5, 0.2)])
def test_the_reflected_force_tracks_the_environment_force_at_a_wall(
    delay: float, loss: float
) -> None:
    network = setup.Network(delay_s=delay, jitter_s=setup.JITTER_SHARE * delay, loss=loss)
    record = setup.run(setup.force_scenario(network, seconds=8.0))
    figures = setup.figures(record)
    assert figures["environment_force_N"] > 2.0  # in contact, pressing
    assert 0.98 < figures["force_ratio"] < 1.02
    assert np.all(record.slave[-1000:] > setup.Wall().position_m)
    assert _never_negative(record)


@pytest.mark.slow
def test_the_command_writes_the_figures_the_table_and_true_findings(tmp_path: Path) -> None:
    out = tmp_path / "teleop"
    completed = subprocess.run(
        [
            sys.executable,
            "-m",
            "pds.clients.cli",
            "experiment",
            "teleop-seed",
            "--seconds",
            "5",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert completed.returncode == 0, completed.stderr
    names = {p.name for p in out.iterdir()}
    assert {
        "README.md",
        "results.json",
        "position-tracking.png",
        "coordination-error.png",
        "channel-energy.png",
        "congestion.png",
        "force-reflection.png",
        "against-delay-and-loss.png",
    } <= names
    results = json.loads((out / "results.json").read_text())
    assert results["findings"]["channel_energy_never_negative_with_the_bound"]
    assert results["findings"]["negative_control_goes_negative"]
    assert "| CSL hold, 500 ms, 20 % loss |" in (out / "README.md").read_text()


def test_the_committed_results_hold() -> None:
    results = json.loads((COMMITTED / "results.json").read_text())
    findings = results["findings"]
    for claim in (
        "traditional_keeps_the_offset",
        "csl_converges",
        "channel_energy_never_negative_with_the_bound",
        "negative_control_goes_negative",
        "csl_hold_converges_under_every_delay_and_loss",
    ):
        assert findings[claim], claim
    low, high = findings["force_ratio_range"]
    assert 0.98 < low <= high < 1.02
    assert max(r["delay_ms"] for r in results["runs"]["sweep_hold"]) == 500
    assert max(r["loss"] for r in results["runs"]["sweep_hold"]) == 0.2


def test_a_run_is_deterministic_for_its_seed() -> None:
    network = setup.Network(delay_s=0.2, jitter_s=0.04, loss=0.2)
    first, again, other = (
        setup.run(setup.Scenario("d", setup.CSL_LAMBDA, network, 3.0, seed=seed))
        for seed in (1, 1, 2)
    )
    np.testing.assert_array_equal(first.slave, again.slave)
    np.testing.assert_array_equal(first.energy, again.energy)
    assert not np.array_equal(first.slave, other.slave)
