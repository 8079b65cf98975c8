"""Force generation in contact, closed loop in MuJoCo: the passive DS polishes a table at a set
force and passes the audit; when the table goes, it sinks only as far as its tank and spring
allow, where the force-fed-forward baseline falls, and the same law without its tank is
flagged (the negative control). `pds experiment contact` writes its outputs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pds.server.control.robot_model import RobotModel
from pds.server.experiments import contact_report as report
from pds.server.experiments import contact_setup as setup


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


def test_the_passive_ds_polishes_at_the_set_force_and_passes_the_audit(
    robot: RobotModel,
) -> None:
    run = setup.run_one(setup.A, 10.0, setup.SurfaceEvent(), 5.0, robot)
    found = report.figures(run, 1e-3)
    assert found["passive"], found["verdict_reasons"]
    moving = found["moving"]
    assert moving["normal_force_mean_N"] == pytest.approx(10.0, abs=0.5)
    assert moving["normal_force_rms_error_N"] < 1.0
    assert moving["path_error_max_mm"] < 6.0
    assert moving["speed_mean_m_per_s"] > 0.05  # it moves along the circle while pressing
    data = run.result.log.data
    # The controller reads the simulator's contact force: the log's normal force is the
    # sensed wrench's normal part, and it pushes the tool up.
    touching = data["normal_force"] > 1.0
    np.testing.assert_allclose(
        data["normal_force"][touching], data["contact_wrench"][touching, 2], rtol=1e-12
    )
    assert run.result.summary["contact_ticks"] > 3000


def test_when_the_table_goes_the_passive_ds_stays_bounded_and_the_baseline_falls(
    robot: RobotModel,
) -> None:
    removed = setup.SurfaceEvent("removed", at_s=2.5)
    passive = setup.run_one(setup.A, 20.0, removed, 4.5, robot)
    baseline = setup.run_one(setup.B, 20.0, removed, 4.5, robot)
    untanked = setup.run_one(setup.A_UNTANKED, 20.0, removed, 4.5, robot)
    found = {
        name: report.figures(run, 1e-3)
        for name, run in (("A", passive), ("B", baseline), ("untanked", untanked))
    }
    assert found["A"]["passive"], found["A"]["verdict_reasons"]
    spring = setup.LAMBDAS[0] * setup.APPROACH_RATE_PER_S
    assert found["A"]["after_event"]["depth_max_mm"] < 1e3 * 20.0 / spring + 10.0
    assert found["A"]["after_event"]["force_work_J"] < found["A"]["after_event"]["tank_at_event_J"]
    assert found["B"]["after_event"]["depth_max_mm"] > 200.0
    assert not found["B"]["passive"]
    # The negative control: the same motion, the force's work unpaid, and the audit says so.
    assert not found["untanked"]["passive"]
    assert found["untanked"]["max_residual_rise_J"] > 0.5


def test_the_command_writes_its_table_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "contact"
    completed = subprocess.run(
        [
            sys.executable,
            "-m",
            "pds.clients.cli",
            "experiment",
            "contact",
            "--seconds",
            "9.2",
            "--forces",
            "10",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert completed.returncode == 0, completed.stderr
    assert "audit: A, A+I and A with a nearly spent tank passive in 7 of 7 runs" in (
        completed.stdout
    )
    results = json.loads((out / "results.json").read_text())
    assert results["findings"]["negative_control_flagged"]
    assert len(results["runs"]) == 11
    for name in ("README.md", "fig-force.png", "fig-path.png", "fig-events.png"):
        assert (out / name).stat().st_size > 1000
    assert "pds experiment contact --seconds 9.2 --forces 10" in (out / "README.md").read_text()
