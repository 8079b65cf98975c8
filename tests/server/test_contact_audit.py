"""Contacts in the energy audit: the arm's contacts with its surroundings are metered from the
simulator's contact forces and booked as a port's work, as a push is (docs/energy-audit.md,
"Contacts"). Without the metering a passive controller pressing on a table leaves joules the
audit cannot explain; with it, a controller that generates energy in contact is still caught."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.robots import IIWA14
from pds.protocol.task import TaskSpec
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import RunResult, run_lockstep
from pds.sim_backend.backend import JointState
from pds.sim_backend.mujoco_backend import DEFAULT_MODEL_PATH, MujocoBackend

TABLE_TOP_Z_M = 0.30
ATTRACTOR_M = [0.55, 0.0, TABLE_TOP_Z_M - 0.03]
"""3 cm into the table: the controller presses on it once it touches."""
SECONDS = 3.0


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@pytest.fixture(scope="module")
def table_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The packaged arm with a table under its end effector (the floor's contact classes)."""
    table = (
        f'<geom name="table" type="box" pos="0.55 0 {TABLE_TOP_Z_M - 0.05}" '
        'size="0.2 0.3 0.05" contype="1" conaffinity="1"/>\n  </worldbody>'
    )
    scene = tmp_path_factory.mktemp("contact") / "table.xml"
    scene.write_text(DEFAULT_MODEL_PATH.read_text().replace("</worldbody>", table, 1))
    return scene


class _ContactsUnmetered(MujocoBackend):
    """Simulates the contacts and reports none of them."""

    def read_state(self) -> JointState:
        return super().read_state()._replace(contact_work_J=None)

    def contact_work_J(self) -> None:
        return None


def _pressing(A: list[list[float]], bypass_tank: bool = False) -> TaskSpec:
    controller: dict[str, object] = {"type": "passive_ds", "lambdas_Ns_per_m": [20.0, 200.0, 200.0]}
    if bypass_tank:
        controller["bypass_tank"] = True
    else:
        controller["tank"] = {"capacity_J": 10.0, "initial_J": 10.0}
    return TaskSpec.model_validate(
        {
            "name": "press-on-the-table",
            "ds": {"type": "linear", "A": A, "attractor": ATTRACTOR_M},
            "controller": controller,
            "orientation": {"damping_Nms_per_rad": 4.0},
            "start": {"position_m": [0.55, 0.08, TABLE_TOP_Z_M + 0.12]},
        }
    )


CONSERVATIVE = [[-1.5, 0.0, 0.0], [0.0, -1.5, 0.0], [0.0, 0.0, -1.5]]
CIRCLING = [[-0.05, -3.0, 0.0], [3.0, -0.05, 0.0], [0.0, 0.0, -1.5]]
"""Round the attractor in the table's plane while pressing down: f_R does work all along."""


def _run(task: TaskSpec, backend: MujocoBackend, robot: RobotModel) -> RunResult:
    return run_lockstep(task, PerturbationFile(), SECONDS, backend, robot)


@pytest.mark.parametrize("friction", [False, True], ids=["no friction", "friction"])
def test_pressing_on_a_table_is_passive_and_the_contacts_close_the_energy(
    robot: RobotModel, table_scene: Path, friction: bool
) -> None:
    backend = MujocoBackend(table_scene, joint_friction=IIWA14.joint_friction if friction else None)
    result = _run(_pressing(CONSERVATIVE), backend, robot)
    summary, data = result.summary, result.log.data
    assert summary["passive"], summary["verdict_reasons"]
    assert summary["contact_ticks"] > 1000
    contact_work = summary["contact_work_J"]
    # The table took energy from the arm, and the metered work explains the simulator's energy.
    assert contact_work < -1e-3
    assert summary["max_simulator_energy_error_J"] < 0.1 * abs(contact_work)
    # The contacts are in supplied (no other port acts here), and not in the joint limits'.
    np.testing.assert_allclose(data["supplied"], data["contact_supplied"], atol=1e-12)
    assert summary["constraint_work_J"] == pytest.approx(0.0, abs=1e-9)


def test_unmetered_the_contacts_are_the_simulators_unexplained_energy(
    robot: RobotModel, table_scene: Path
) -> None:
    task = _pressing(CONSERVATIVE)
    metered = _run(task, MujocoBackend(table_scene), robot).summary
    unmetered = _run(task, _ContactsUnmetered(table_scene), robot).summary
    assert unmetered["contact_ticks"] == 0 and unmetered["energy_supplied_J"] == 0.0
    assert unmetered["max_simulator_energy_error_J"] > 0.5 * abs(metered["contact_work_J"])
    assert metered["max_simulator_energy_error_J"] < 0.1 * abs(metered["contact_work_J"])


def test_a_generator_pressing_on_the_table_is_caught(robot: RobotModel, table_scene: Path) -> None:
    """The contacts' dissipation is the table's, booked at its port: it cannot pay for what a
    tank-bypassed controller generates."""
    passive = _run(_pressing(CIRCLING), MujocoBackend(table_scene), robot).summary
    assert passive["passive"], passive["verdict_reasons"]
    generator = _run(_pressing(CIRCLING, bypass_tank=True), MujocoBackend(table_scene), robot)
    summary = generator.summary
    # The table took a good share of what the controller made, and it still shows.
    assert summary["contact_ticks"] > 300 and summary["contact_work_J"] < -0.1
    assert not summary["ledger_passive"] and not summary["independent_passive"]
    assert summary["max_residual_drawup_J"] > 10 * summary["passivity_tolerance_J"]


def test_no_contact_reports_none(robot: RobotModel) -> None:
    backend = MujocoBackend()
    result = _run(_pressing(CONSERVATIVE), backend, robot)
    assert backend.contact_work_J() is None and backend.read_state().contact_work_J is None
    assert result.summary["contact_ticks"] == 0
    assert not result.log.data["contact_supplied"].any()
