"""λ_1 calibrated the paper's way: the smallest that starts the arm from its points of
departure against its joint friction, found by a doubling grid and bisection (`pds experiment
plate-insertion --calibrate-lambda1`), and the friction scaled until that is the paper's 20."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pds.server.control.robot_model import RobotModel
from pds.server.experiments import lambda1_calibration as calibration
from pds.server.experiments import plate_insertion as setup
from tests.conftest import run_pds


def test_the_calibration_brackets_the_start_above_the_quasi_static_breakaway(
    tmp_path: Path,
) -> None:
    """Through the CLI at location-1, paper-ratio friction, from every start: each bracket is
    1 % wide, its lower end does not take the flange out of the 5 cm ball in 4 s and its upper
    end does; the value lies above the torque balance at rest; the largest is the paper's 20
    N·s/m within the scale's tolerance (location-1's is at most location-3's, which sets it)."""
    result = run_pds(
        "experiment", "plate-insertion", "--calibrate-lambda1", "--locations", "1",
        "--friction", "paper-ratio", "--out", str(tmp_path), timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "lambda1_calibration.json").read_text())
    assert report == json.loads(result.stdout)
    found = report["settings"]["paper-ratio"]
    assert len(found["calibrations"]) == len(calibration.STARTS)
    assert [c["start"] for c in found["calibrations"]][:2] == ["centre", "seed 0"]
    for entry in found["calibrations"]:
        upper, lower = entry["lambda_1_Ns_per_m"], entry["below_Ns_per_m"]
        assert upper - lower <= calibration.RESOLUTION * upper + 1e-4
        assert entry["quasi_static_Ns_per_m"] < upper
        by_lambda = {t["lambda_1_Ns_per_m"]: t for t in entry["trials"]}
        assert by_lambda[upper]["moved"] and not by_lambda[lower]["moved"]
        # The flange goes farther the larger λ_1, which the bisection relies on: every λ_1
        # that moved it lies above every one that did not, and those crept the more the
        # larger (a release stops once the flange is out of the ball).
        held = sorted(
            (t["lambda_1_Ns_per_m"], t["displacement_mm"])
            for t in entry["trials"]
            if not t["moved"]
        )
        moved = [t["lambda_1_Ns_per_m"] for t in entry["trials"] if t["moved"]]
        assert held[-1][0] < min(moved)
        assert np.all(np.diff([crept for _, crept in held]) >= 0.0)
    assert 0.8 * 20.0 < found["lambda_1_Ns_per_m"] <= 20.0 * (1 + calibration.SCALE_TOLERANCE)
    assert "starts the arm from every start" in result.stderr


def test_the_quasi_static_breakaway_is_the_first_joint_to_exceed_its_friction() -> None:
    """At rest the joint torque is λ_1 J_pᵀ φ: the prediction is where the first joint's share
    reaches its Coulomb level."""
    robot = RobotModel()
    phi = np.array([0.0, 0.6, 0.15])
    friction = setup.JOINT_FRICTION
    predicted, joint = calibration.quasi_static(robot, phi, friction)
    q0 = setup.start_configuration(robot, np.asarray(setup.START_CENTER_M))
    load = np.abs(robot.compute(q0, np.zeros(7)).jacobian[:3].T @ (predicted * phi))
    assert load[joint] == pytest.approx(friction.coulomb_Nm[joint])
    assert np.all(load <= np.asarray(friction.coulomb_Nm) + 1e-12)


def test_the_scale_search_steps_by_the_ratio_until_the_paper_s_lambda_1(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The search's logic, on a stand-in calibration whose λ_1 grows as the friction's square
    root times 8 (not in proportion, so that it takes more than one step)."""

    def stand_in(friction, locations, ds, starts):  # type: ignore[no-untyped-def]
        scale = friction.coulomb_Nm[0] / setup.JOINT_FRICTION.coulomb_Nm[0]
        value = 8.0 * np.sqrt(scale) * 2.0
        return [calibration.Calibration("location-1", None, value, value, 1.0, 0, ())]

    monkeypatch.setattr(calibration, "calibrate_all", stand_in)
    steps = calibration.paper_ratio_scale(setup.JOINT_FRICTION)
    assert steps[0].scale == 1.0 and steps[0].lambda_1_Ns_per_m == pytest.approx(16.0)
    assert abs(steps[-1].lambda_1_Ns_per_m / 20.0 - 1.0) <= calibration.SCALE_TOLERANCE
    assert 1.0 < steps[-1].scale < 1.25**2 * 1.05

    def stuck(friction, locations, ds, starts):  # type: ignore[no-untyped-def]
        return [calibration.Calibration("location-1", None, 5.0, 5.0, 1.0, 0, ())]

    monkeypatch.setattr(calibration, "calibrate_all", stuck)
    with pytest.raises(RuntimeError, match="no friction scale"):
        calibration.paper_ratio_scale(setup.JOINT_FRICTION)
