"""Task switches and gain changes in lockstep simulation, as the node makes them, audited by
the ledger and by the independent recomputation across every switch."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec
from pds.server.control.robot_model import RobotModel
from pds.server.control.task_space import TaskSpaceController
from pds.server.runtime.lockstep import RunResult, TaskChange, run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend

ATTRACTOR = [0.55, 0.0, 0.35]
FIRST: dict[str, Any] = {
    "name": "first",
    "ds": {"type": "linear", "A": (-1.5 * np.eye(3)).tolist(), "attractor": ATTRACTOR},
    "start": {"position_m": [0.55, 0.2, 0.5]},
    "orientation": {"stiffness_Nm_per_rad": 10.0},
    "controller": {
        "type": "passive_ds",
        "lambdas_Ns_per_m": [30.0, 150.0, 150.0],
        "tank": {"capacity_J": 5.0, "initial_J": 3.0},
    },
}
# A gain change (the same DS and orientation: it carries the motion), a switch to another DS
# with a posture spring, and a switch back into a smaller tank.
GAINS = {**FIRST, "controller": {**FIRST["controller"], "lambdas_Ns_per_m": [60.0, 100.0, 250.0]}}
OTHER = {
    **FIRST,
    "name": "other",
    "ds": {"type": "linear", "A": (-2.0 * np.eye(3)).tolist(), "attractor": [0.5, -0.15, 0.45]},
    "posture": {"stiffness_Nm_per_rad": 2.0},
}
BACK = {
    **FIRST,
    "name": "back",
    "controller": {**FIRST["controller"], "tank": {"capacity_J": 2.0, "initial_J": 0.0}},
}
PUSH = PerturbationFile.model_validate(
    {"profiles": [{"type": "step", "start_s": 0.5, "end_s": 1.2, "force": [0.0, 0.0, 10.0]}]}
)


def _run(changes: list[tuple[float, dict[str, Any]]], seconds: float = 8.0) -> RunResult:
    return run_lockstep(
        TaskSpec.model_validate(FIRST),
        PUSH,
        seconds,
        MujocoBackend(),
        RobotModel(),
        changes=[TaskChange(t, TaskSpec.model_validate(task)) for t, task in changes],
    )


def test_switches_and_gain_changes_mid_run_are_passive_by_both_audits() -> None:
    summary = _run([(1.0, GAINS), (2.5, OTHER), (5.0, BACK)]).summary
    assert [change["made_s"] for change in summary["changes"]] == [1.0, 2.5, 5.0]
    assert all(change["cost_J"] > 0.0 for change in summary["changes"])
    assert summary["passive"], summary["verdict_reasons"]
    assert summary["max_independent_drawup_J"] < 1e-9
    # The recomputation paid each switch itself, from its own potentials: it agrees.
    assert summary["max_tank_difference_J"] < 1e-9
    assert summary["max_closure_gap_J"] < 1e-9
    assert summary["final_position_error_m"] < 5e-3


def test_an_unaffordable_switch_is_refused_after_the_wait() -> None:
    far = {**OTHER, "ds": {**OTHER["ds"], "attractor": [0.2, 0.5, 0.9]}}
    far["controller"] = {**FIRST["controller"], "lambdas_Ns_per_m": [400.0, 400.0, 400.0]}
    summary = _run([(1.0, far)], seconds=7.0).summary
    (change,) = summary["changes"]
    assert change["made_s"] is None and change["cost_J"] > 5.0
    assert summary["passive"], summary["verdict_reasons"]
    assert summary["final_position_error_m"] < 5e-3  # the first task went on


def test_a_switch_the_tank_does_not_pay_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    """A controller that takes over without paying the storage its potential adds: the
    ledger's residual jumps by the cost, and the tank re-integrated from the gates, which pays
    the switch from its own recomputed potentials, no longer matches the controller's."""
    honest = TaskSpaceController.take_over_from

    def free_switch(self: TaskSpaceController, previous: TaskSpaceController, cost: float) -> None:
        honest(self, previous, 0.0)

    monkeypatch.setattr(TaskSpaceController, "take_over_from", free_switch)
    summary = _run([(2.5, OTHER)], seconds=4.0).summary
    assert summary["changes"][0]["cost_J"] > 0.5
    assert not summary["passive"]
    assert not summary["independent_passive"]
    assert summary["max_residual_drawup_J"] > 0.5
    assert summary["max_tank_difference_J"] > 0.5


def test_a_switch_into_a_schedule_pays_its_first_step() -> None:
    """The candidate's cost is its potential at its own λ_1; its schedule then moves λ_1 at its
    first tick. That step is storage too, and is paid (found by `pds sweep`, seed 1, #16)."""
    scheduled = {
        **OTHER,
        "controller": {
            **FIRST["controller"],
            "lambdas_Ns_per_m": [13.0, 175.0, 115.0],
            "schedule": {
                "variable": "distance",
                "points": [
                    {"at": 0.0, "lambdas_Ns_per_m": [99.0, 277.0, 166.0]},
                    {"at": 0.15, "lambdas_Ns_per_m": [44.0, 67.0, 145.0]},
                ],
            },
        },
    }
    summary = _run([(2.0, scheduled)], seconds=5.0).summary
    assert summary["changes"][0]["made_s"] == 2.0
    assert summary["passive"], summary["verdict_reasons"]
    assert summary["max_tank_difference_J"] < 1e-9
    assert summary["max_closure_gap_J"] < 1e-9


def test_a_switch_hands_the_energy_totals_over_rather_than_copying_them() -> None:
    """One totals object books the whole run: the new controller takes the old one's."""
    from pds.server.control.factory import build_controller

    robot = RobotModel()
    first = build_controller(TaskSpec.model_validate(FIRST), robot.joint_limits, 1e-3)
    second = build_controller(TaskSpec.model_validate(OTHER), robot.joint_limits, 1e-3)
    totals = first._totals
    totals.dissipated_J = 1.25
    second.take_over_from(first, 0.0)
    assert second._totals is totals
    assert second.energy_state().dissipated_J == 1.25
