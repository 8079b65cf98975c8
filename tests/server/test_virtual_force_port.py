"""The virtual force port: a force added to the command as Jᵀ F (as it reaches a real arm)
moves the arm like the simulator's physical push, stays within the torque bound, and its work
is in the audit as supplied energy."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec
from pds.server.control import control_loop
from pds.server.control.control_loop import headroom_scale
from pds.server.control.robot_model import RobotModel
from pds.server.control.start_pose import start_configuration
from pds.server.runtime.lockstep import RunResult, run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend

TASK = TaskSpec.model_validate(
    {
        "name": "hold-here",
        "ds": {"type": "linear", "A": (-1.5 * np.eye(3)).tolist(), "attractor": [0.55, 0.0, 0.4]},
        "start": {"position_m": [0.55, 0.0, 0.4]},
    }
)
SECONDS = 2.5


def _push(port: str, force_N: float = 15.0) -> PerturbationFile:
    return PerturbationFile.model_validate(
        {
            "port": port,
            "profiles": [
                {"type": "step", "start_s": 0.5, "end_s": 1.5, "force": [0.0, force_N, 0.0]}
            ],
        }
    )


def _run(port: str, task: TaskSpec = TASK, **options: Any) -> RunResult:
    return run_lockstep(task, _push(port, **options), SECONDS, MujocoBackend(), RobotModel())


def test_a_virtual_push_moves_the_arm_as_the_physical_one_and_is_supplied_energy() -> None:
    virtual, physical = _run("virtual"), _run("physical")
    y_virtual = virtual.log.data["ee_position"][:, 1]
    y_physical = physical.log.data["ee_position"][:, 1]
    assert y_virtual.max() > 0.02, "the virtual push did not move the arm"
    # The same push (the physical one's Jacobian moves within the simulator's RK4 step).
    assert abs(y_virtual.max() - y_physical.max()) < 0.01 * y_physical.max()
    summary = virtual.summary
    assert summary["passive"], summary["verdict_reasons"]
    assert summary["ledger_passive"] and summary["independent_passive"]
    assert summary["energy_entered_J"] > 0.05  # the push's work came in through the port
    data = virtual.log.data
    torque = data["tau_virtual"]
    assert np.abs(torque).max() > 1.0 and np.all(data["tau_ext"] == torque)
    written = data["tau"] + torque  # controller + virtual, within the torque bound
    assert np.all(np.abs(written) <= RobotModel().joint_limits.torque_Nm + 1e-9)


def test_a_virtual_push_beyond_the_torque_bound_is_scaled_into_it() -> None:
    """A 5 kN push: the loop lets through the share that fits beside the controller's torque,
    as a wrench (the same direction), not joint by joint."""
    robot = RobotModel()
    huge = np.array([0.0, 5000.0, 0.0, 0.0, 0.0, 0.0])
    loop = control_loop.ControlLoop(robot, TASK, 1e-3, virtual_port=lambda *_: huge)
    backend = MujocoBackend()
    backend.reset(start_configuration(robot, TASK.start))
    record = loop.step(backend.read_state(), 0.0)
    bound = loop.controller.torque_bound
    assert record.virtual_torque is not None and record.virtual_wrench is not None
    assert 0.0 < record.virtual_scale < 1.0
    np.testing.assert_allclose(record.virtual_wrench, record.virtual_scale * huge)
    np.testing.assert_allclose(record.virtual_torque, record.kin.jacobian.T @ record.virtual_wrench)
    assert np.all(np.abs(record.torque) <= bound + 1e-9)
    assert np.isclose(np.max(np.abs(record.torque) / bound), 1.0)  # all the room there was


def test_the_audit_sees_a_virtual_force_left_out_of_the_ports(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The negative control: a loop that adds the virtual torque but does not book its work
    as supplied energy is caught by both audits."""
    real_step = control_loop.ControlLoop.step

    def unmetered(self: control_loop.ControlLoop, *args: Any, **kwargs: Any) -> Any:
        self._held_virtual_torque = None  # forget what the port added over the last period
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(control_loop.ControlLoop, "step", unmetered)
    summary = _run("virtual").summary
    assert not summary["passive"]
    assert not summary["ledger_passive"]


def test_headroom_scale() -> None:
    bound = np.array([10.0, 10.0])
    assert headroom_scale(np.array([0.0, 0.0]), np.array([5.0, -5.0]), bound) == 1.0
    assert headroom_scale(np.array([8.0, 0.0]), np.array([4.0, 1.0]), bound) == 0.5
    assert headroom_scale(np.array([8.0, 0.0]), np.array([-4.0, 0.0]), bound) == 1.0
    assert headroom_scale(np.array([10.0, 0.0]), np.array([1.0, 0.0]), bound) == 0.0
    assert headroom_scale(np.array([3.0, 0.0]), np.zeros(2), bound) == 1.0
