"""Controller B's gains by the paper's rule: the smallest stiffness that reaches the final point
in free motion, critically damped on the arm's task-space inertia."""

from __future__ import annotations

import numpy as np
import pytest

from pds.server.control.robot_model import RobotModel
from pds.server.experiments import plate_b_gains as b_gains
from pds.server.experiments import plate_insertion as setup


def test_the_task_space_inertia_is_the_flanges_mass_and_sets_critical_damping() -> None:
    robot = RobotModel()
    q0 = setup.start_configuration(robot, setup.start_position(None))
    inertia = b_gains.task_space_inertia_kg(robot, q0)
    np.testing.assert_allclose(inertia, inertia.T, atol=1e-9)
    eigenvalues = np.linalg.eigvalsh(inertia)
    assert np.all(eigenvalues > 0.5) and np.all(eigenvalues < 50.0)
    largest = b_gains.largest_inertia_kg(robot, (None, 0, 1))
    assert largest >= eigenvalues.max()
    assert b_gains.critical_damping(100.0, 4.0) == pytest.approx(40.0)
    sweep = b_gains.damping_sweep(80.0)
    assert sweep[0] == 20.0 and sweep[-1] == 80.0 and len(sweep) == b_gains.DAMPING_SWEEP_STEPS


def test_the_fixed_stiffness_reaches_the_final_point_in_free_motion_and_half_of_it_does_not() -> (
    None
):
    """At location-1, paper-ratio friction: k as fixed ends within 5 mm of the attractor in
    15 s, critically damped; k/2 stays farther (the joints' friction holds it)."""
    location = setup.LOCATIONS[0]
    friction = setup.FRICTION_SETTINGS["paper-ratio"]
    inertia = b_gains.largest_inertia_kg(RobotModel(), (None, 0, 1, 2, 3, 4))
    stiffness = b_gains.B_STIFFNESS_N_PER_M["paper-ratio"]
    errors = []
    for k in (stiffness, stiffness / 2):
        gains = setup.Gains(20.0, k, b_gains.critical_damping(k, inertia))
        errors.append(b_gains.free_motion_error(location, gains, friction, 15.0))
    assert errors[0] <= b_gains.REACHED_WITHIN_M < errors[1]
