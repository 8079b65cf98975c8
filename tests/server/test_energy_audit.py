"""The audit's verdict: the dissipation inequality on every interval, no tank deficit, the tank
within [0, s̄]. Each rule is broken on purpose, in the audit alone and in a closed-loop run."""

from __future__ import annotations

from typing import Any

import pytest

from pds.server.control import passive_ds, task_space
from pds.server.control.tank import TankGates, TankStep
from pds.server.control.task_space import EnergyState
from pds.server.runtime.energy_audit import EnergyAudit
from tests.conftest import Simulate


def _feed(audit: EnergyAudit, storages: list[float], **energy: float) -> None:
    """Ticks of a robot at rest with no port work, whose storage is the tank's level."""
    for level in storages:
        state = {"potential_J": 0.0, "tank_J": level, "dissipated_J": 0.0}
        state |= {"generated_J": 0.0, "tank_deficit_J": 0.0} | energy
        audit.record(0.0, EnergyState(**state), port_work_J=0.0)


def test_generation_hidden_by_earlier_dissipation_is_flagged() -> None:
    """1 J dissipated, then 0.5 J generated: the residual never rises above its start, so the
    old verdict (its largest value) passed; the rise over the later interval does not."""
    audit = EnergyAudit(tank_capacity_J=10.0)
    _feed(audit, [5.0, 4.0, 4.5])
    assert audit.max_residual_J == 0.0  # the old verdict: within the 10 mJ tolerance
    assert audit.max_drawup_J == pytest.approx(0.5)
    verdict = audit.verdict
    assert not verdict.passive
    assert verdict.reasons == (
        "the residual rose 0.5 J over an interval (tolerance 0.01 J): energy was generated",
    )


def test_a_negative_tank_is_flagged() -> None:
    audit = EnergyAudit(tank_capacity_J=10.0)
    # As the issue measured: the clamp removed, the tank at −44 J, the residual flat (the
    # storage is all in the tank here, so the residual falls; nothing rises).
    _feed(audit, [1.0, -44.0])
    assert audit.max_drawup_J == 0.0
    assert audit.verdict.reasons == ("the tank went below empty (-44 J)",)


def test_a_tank_above_its_capacity_is_flagged() -> None:
    audit = EnergyAudit(tank_capacity_J=10.0)
    _feed(audit, [10.0, 9.0, 9.0])
    assert audit.passive
    audit.tank_capacity_J = 5.0  # a switch to a smaller tank that kept the old level
    _feed(audit, [9.0])
    assert audit.verdict.reasons == ("the tank went 4 J above its capacity",)


def test_a_deficit_is_flagged_even_when_the_residual_stays_flat() -> None:
    audit = EnergyAudit(tank_capacity_J=10.0)
    _feed(audit, [0.0, 0.0], tank_deficit_J=2e-6)
    assert audit.max_drawup_J == 0.0
    assert audit.verdict.reasons == ("the tank owed 2e-06 J it could not pay",)


def test_a_tankless_controller_is_judged_by_its_residual_alone() -> None:
    audit = EnergyAudit(tank_capacity_J=None)
    _feed(audit, [0.0, 0.0, 0.0])
    assert audit.passive


def _rotational_task() -> dict[str, Any]:
    return {
        "ds": {
            "type": "linear",
            "A": [[-1.0, -2.0, 0.0], [2.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
            "attractor": [0.55, 0.0, 0.35],
        },
        "controller": {"type": "passive_ds", "tank": {"capacity_J": 1.0, "initial_J": 0.2}},
        "start": {"position_m": [0.55, 0.2, 0.45]},
    }


def test_a_tank_that_is_not_clamped_nor_gated_fails_the_verdict(
    simulate: Simulate, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The issue's experiment: with the clamp in tank.py removed and β forced to 1, the tank
    went to −44 J and the run still reported `passive: true`. The verdict now catches it."""
    honest = simulate(_rotational_task(), seconds=4.0)
    assert honest.summary["passive"], honest.summary["verdict_reasons"]

    def unclamped(s: float, change_J: float, _params: object) -> TankStep:
        return TankStep(s + change_J, 0.0, 0.0)

    def always_open(*_args: object, **_kwargs: object) -> TankGates:
        return TankGates(alpha=1.0, beta_s=1.0, beta_r=1.0)

    monkeypatch.setattr(task_space, "update_level", unclamped)
    monkeypatch.setattr(passive_ds, "flow_gates", always_open)
    broken = simulate(_rotational_task(), seconds=4.0)
    summary = broken.summary
    assert summary["tank_min_J"] < 0.0
    assert not summary["passive"]
    assert any("below empty" in reason for reason in summary["verdict_reasons"])


# -- the independent audit -----------------------------------------------------------------------


SPRINGS_TASK: dict[str, Any] = {
    "ds": {
        "type": "linear",
        "A": [[-1.5, 0.0, 0.0], [0.0, -1.5, -3.0], [0.0, 3.0, -1.5]],
        "attractor": [0.55, 0.0, 0.35],
    },
    "controller": {"type": "passive_ds", "tank": {"capacity_J": 2.0, "initial_J": 1.0}},
    "orientation": {"stiffness_Nm_per_rad": 10.0, "damping_Nms_per_rad": 2.0},
    "posture": {"stiffness_Nm_per_rad": 2.0},
    "limits": {
        "workspace": {"min_m": [0.3, -0.3, 0.2], "max_m": [0.8, 0.3, 0.6], "stiffness_N_per_m": 500}
    },
    "start": {"position_m": [0.55, 0.25, 0.55]},
}
PUSH = [{"type": "step", "start_s": 1.0, "end_s": 1.5, "force": [0.0, 0.0, -15.0]}]


@pytest.mark.parametrize(
    "task",
    [
        SPRINGS_TASK,
        _rotational_task(),
        {**_rotational_task(), "controller": {"type": "baseline_impedance"}},
        {**_rotational_task(), "controller": {"type": "passive_ds", "bypass_tank": True}},
    ],
    ids=["springs-and-walls", "rotational", "baseline", "bypassed-tank"],
)
def test_the_closure_identity_holds_and_the_recomputed_tank_is_the_ledgers(
    simulate: Simulate, task: dict[str, Any]
) -> None:
    """residual = simulator error − dissipated + generated + deficit, to round-off; and the
    tank re-integrated from the simulator's kinematics, a new DS evaluator and the logged gates
    is the controller's own, to round-off, springs, walls and the routed posture included."""
    summary = simulate(task, PUSH, seconds=4.0).summary
    assert summary["independent_audit"]
    assert summary["max_closure_gap_J"] < 1e-9
    assert summary["max_tank_difference_J"] < 1e-9
    assert summary["max_simulator_energy_error_J"] < 1e-6  # RK4, no contact, no joint limit


def test_the_independent_audit_agrees_on_honest_and_failing_controllers(
    simulate: Simulate,
) -> None:
    honest = simulate(SPRINGS_TASK, PUSH, seconds=4.0).summary
    assert honest["passive"] and honest["ledger_passive"] and honest["independent_passive"]
    assert honest["max_port_bound_J"] < 0.0
    baseline = simulate(
        {**_rotational_task(), "controller": {"type": "baseline_impedance"}}, PUSH, seconds=4.0
    ).summary
    assert not baseline["ledger_passive"] and not baseline["independent_passive"]
    assert baseline["max_port_bound_J"] > baseline["passivity_tolerance_J"]  # needs no tank


def test_a_controller_that_hides_its_generation_fools_its_own_books_not_the_independent_audit(
    simulate: Simulate, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A tank-bypassed controller that reports its generated energy as a fall of its potential:
    the ledger's residual takes the controller's word and stays flat; the independent one
    recomputes the potential from the pose and finds the energy."""
    real = task_space.TaskSpaceController.energy_state

    def disguised(self: task_space.TaskSpaceController) -> EnergyState:
        state = real(self)
        return state._replace(potential_J=state.potential_J - state.generated_J, generated_J=0.0)

    monkeypatch.setattr(task_space.TaskSpaceController, "energy_state", disguised)
    task = {**_rotational_task(), "controller": {"type": "passive_ds", "bypass_tank": True}}
    summary = simulate(task, [], seconds=4.0).summary
    assert summary["ledger_passive"]  # fooled
    assert not summary["independent_passive"] and not summary["passive"]
    assert summary["max_independent_drawup_J"] > 10 * summary["passivity_tolerance_J"]
