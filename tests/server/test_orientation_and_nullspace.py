"""Rotation held by damping alone under a push; nullspace motion of the redundant arm decays."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec
from pds.server.control.inverse_kinematics import solve_position
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend
from tests.conftest import Simulate

ATTRACTOR = [0.55, 0.0, 0.35]


def _rotation_angles_deg(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """Angle between the end-effector orientation at each sample and at the first [deg]."""
    model = robot.pin_model
    data = model.createData()
    frame = robot.ee_frame_id
    rotations = []
    for qi in q:
        pin.framesForwardKinematics(model, data, qi)
        rotations.append(data.oMf[frame].rotation.copy())
    return np.array([np.degrees(np.linalg.norm(pin.log3(rotations[0].T @ r))) for r in rotations])


def test_orientation_damping_keeps_orientation_under_a_push(
    simulate: Simulate, robot: RobotModel
) -> None:
    task = {
        "ds": {"type": "linear", "A": (-1.5 * np.eye(3)).tolist(), "attractor": ATTRACTOR},
        "orientation": {"damping_Nms_per_rad": 4.0},
        "start": {"position_m": ATTRACTOR},
    }
    push = {"type": "step", "start_s": 0.5, "end_s": 1.0, "force": [0.0, 10.0, 0.0]}
    result = simulate(task, [push], seconds=4.0)
    path = result.log.data["ee_position"]
    assert np.linalg.norm(path - path[0], axis=1).max() > 0.1  # a real push: > 10 cm
    angles = _rotation_angles_deg(robot, result.log.data["q"][::20])
    assert angles.max() < 5.0, angles.max()
    assert result.summary["passive"] is True


def test_nullspace_motion_decays(robot: RobotModel) -> None:
    """Start at the attractor with a pure nullspace velocity: it is damped out, the end effector
    stays put (the damping is projected into the nullspace)."""
    spec = TaskSpec.model_validate(
        {
            "ds": {"type": "linear", "A": (-1.5 * np.eye(3)).tolist(), "attractor": ATTRACTOR},
            "posture": {"damping_Nms_per_rad": 2.0},
            "start": {"position_m": ATTRACTOR},
        }
    )
    q0 = solve_position(robot, np.asarray(ATTRACTOR))
    jacobian = robot.compute(q0, np.zeros(7)).jacobian
    _, _, vt = np.linalg.svd(jacobian)
    nullspace_direction = vt[-1]  # J n = 0
    initial_speed = 0.5  # [rad/s] along the self-motion

    class StartedBackend(MujocoBackend):
        """Keeps the initial self-motion that run_lockstep's reset would clear."""

        def reset(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
            super().reset(q, initial_speed * nullspace_direction)

    result = run_lockstep(spec, PerturbationFile(profiles=[]), 3.0, StartedBackend(), robot)
    dq = result.log.data["dq"]
    speeds = np.linalg.norm(dq, axis=1)
    assert speeds[0] > 0.4
    assert speeds[-1] < 0.05 * speeds[0]
    path = result.log.data["ee_position"]
    assert np.linalg.norm(path - path[0], axis=1).max() < 0.01
    assert result.summary["passive"] is True
