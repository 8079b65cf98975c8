"""Teleoperating the 7-DoF arm's end effector (3-DoF) over seeded random networks: one-way delays
up to 500 ms with jitter, 0–20 % loss, reordering. The robot side is the node's own session
code in lockstep on MuJoCo (`pds.clients.bench.teleop`): the channel's stored energy never goes
below zero, the robot's audit holds on every interval, and the new architecture drives the
master's initial offset and its step to the end effector, where the traditional one does not."""

from __future__ import annotations

import numpy as np
import pytest

from pds.clients.bench.teleop import TeleopScenario, run_teleop_arm
from pds.server.control.robot_model import RobotModel


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_the_channel_stays_passive_and_tracks_on_any_network(seed: int, robot: RobotModel) -> None:
    rng = np.random.default_rng(seed)
    delay = float(rng.uniform(0.0, 0.5))
    scenario = TeleopScenario(
        delay_s=delay,
        jitter_s=float(rng.uniform(0.0, 0.3)) * delay,
        loss=float(rng.uniform(0.0, 0.2)),
        seconds=8.0,
        seed=seed,
    )
    run = run_teleop_arm(scenario, robot)
    assert run.min_channel_energy_J >= -1e-9, scenario
    assert min(run.min_master_view_J, run.min_slave_view_J) >= -1e-9, scenario
    assert run.passive, (scenario, run.verdict_reasons)
    # The end effector follows the 5 cm step as far as the robot's home spring lets it, and
    # master and slave meet (the 3 cm initial offset in z is gone).
    assert run.followed_share > 0.5, (scenario, run.followed_share)
    assert run.final_error_m < 0.02, (scenario, run.final_error_m)
    # At rest, the force reflected to the master is the force on the robot's end effector.
    assert np.allclose(run.reflected_N, run.robot_force_N, atol=0.05), run


def test_the_traditional_architecture_does_not_track_position(robot: RobotModel) -> None:
    """λ = 0 (velocity waves): the same network and step, and the end effector stays put."""
    traditional = run_teleop_arm(TeleopScenario(delay_s=0.2, lam_per_s=0.0, seconds=6.0), robot)
    assert traditional.passive and traditional.min_channel_energy_J >= -1e-9
    assert traditional.followed_share < 0.1
    assert traditional.final_error_m > 0.03
