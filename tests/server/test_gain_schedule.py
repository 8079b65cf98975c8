"""Gain schedules: gains follow the schedule, λ_1 rises only as fast as the tank can pay, the
audit stays within tolerance, and the schedule completes once affordable."""

from __future__ import annotations

import numpy as np
import pytest

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec
from pds.server.control.factory import build_controller
from pds.server.control.passive_ds import PassiveDSController
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend

ATTRACTOR = [0.55, 0.0, 0.35]


def _task(schedule: dict, capacity: float = 10.0) -> TaskSpec:
    return TaskSpec.model_validate(
        {
            "ds": {
                "type": "linear",
                "A": [[-1.5, 0, 0], [0, -1.5, -2.0], [0, 2.0, -1.5]],
                "attractor": ATTRACTOR,
            },
            "controller": {
                "type": "passive_ds",
                "lambdas_Ns_per_m": [20.0, 200.0, 200.0],
                "schedule": schedule,
                "tank": {"capacity_J": capacity, "initial_J": capacity},
            },
            "start": {"position_m": [0.55, 0.2, 0.5]},
        }
    )


def _run(task: TaskSpec, robot: RobotModel, seconds: float) -> tuple[dict, PassiveDSController]:
    """run_lockstep, keeping the controller it built to look at its final gains."""
    built: list[PassiveDSController] = []
    import pds.server.control.control_loop as lockstep

    def keep(*args: object, **kwargs: object) -> PassiveDSController:
        controller = build_controller(*args, **kwargs)  # type: ignore[arg-type]
        assert isinstance(controller, PassiveDSController)
        built.append(controller)
        return controller

    original = lockstep.build_controller
    lockstep.build_controller = keep  # type: ignore[assignment]
    try:
        push = PerturbationFile.model_validate(
            {"profiles": [{"type": "step", "start_s": 0.3, "end_s": 0.8, "force": [0, 8.0, 0]}]}
        )
        result = run_lockstep(task, push, seconds, MujocoBackend(), robot)
    finally:
        lockstep.build_controller = original  # type: ignore[assignment]
    return result.summary, built[0]


def test_time_schedule_during_motion_is_followed_and_passive(robot: RobotModel) -> None:
    schedule = {
        "variable": "time",
        "points": [
            {"at": 0.0, "lambdas_Ns_per_m": [20.0, 200.0, 200.0]},
            {"at": 2.0, "lambdas_Ns_per_m": [40.0, 120.0, 300.0]},
        ],
    }
    summary, controller = _run(_task(schedule), robot, seconds=4.0)
    assert summary["passive"] is True, summary
    np.testing.assert_allclose(controller.lambdas, [40.0, 120.0, 300.0])


def test_distance_schedule_stiffens_near_the_attractor(robot: RobotModel) -> None:
    schedule = {
        "variable": "distance",
        "points": [
            {"at": 0.01, "lambdas_Ns_per_m": [60.0]},
            {"at": 0.1, "lambdas_Ns_per_m": [20.0]},
        ],
    }
    summary, controller = _run(_task(schedule), robot, seconds=6.0)
    assert summary["passive"] is True, summary
    distance = summary["final_position_error_m"]
    expected = np.interp(distance, [0.01, 0.1], [60.0, 20.0])
    np.testing.assert_allclose(controller.lambdas, expected, rtol=0.02)
    assert controller.lambdas[0] > 20.0


def test_a_rise_the_tank_cannot_pay_ramps_and_completes_once_affordable(
    robot: RobotModel,
) -> None:
    """With a 0.2 J tank, λ_1: 20 → 400 N·s/m at once would need ≈ 380·V_C ≫ 0.2 J away from
    the attractor; it ramps as the tank allows and arrives as the arm converges (V_C → 0)."""
    schedule = {
        "variable": "time",
        "points": [{"at": 0.0, "lambdas_Ns_per_m": [400.0, 200.0, 200.0]}],
    }
    summary, controller = _run(_task(schedule, capacity=0.2), robot, seconds=10.0)
    assert summary["passive"] is True, summary
    assert summary["tank_deficit_J"] == pytest.approx(0.0, abs=1e-6)
    assert controller.lambdas[0] == pytest.approx(400.0)


def test_schedule_validation_names_the_problem() -> None:
    with pytest.raises(ValueError, match="must increase strictly"):
        _task(
            {
                "variable": "time",
                "points": [
                    {"at": 1.0, "lambdas_Ns_per_m": [20.0]},
                    {"at": 1.0, "lambdas_Ns_per_m": [30.0]},
                ],
            }
        )
    with pytest.raises(ValueError, match="lambdas per point"):
        _task({"variable": "time", "points": [{"at": 0.0, "lambdas_Ns_per_m": [1.0, 2.0]}]})
