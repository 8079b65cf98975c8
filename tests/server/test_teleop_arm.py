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
from pds.server.service.teleop_slave import SlaveExchange, TeleopSlave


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


_HARD_CLIPPING = TeleopScenario(
    delay_s=0.1, seconds=3.0, max_force_N=2.0, step_m=(0.0, 0.3, 0.0), seed=5
)
"""A 30 cm step of the master's hand against a 2 N session limit: the master's wave asks for
about twenty times the limit."""


def test_under_hard_clipping_the_wave_back_is_the_applied_forces(robot: RobotModel) -> None:
    """The slave's port ledger: with its force clipped hard, the wave back is formed from the
    force the robot felt, so the port's power F r_d equals ½(u² − v²) on every tick (to
    rounding), the channel's stored energy stays ≥ 0, and the robot's audit holds."""
    run = run_teleop_arm(_HARD_CLIPPING, robot)
    assert run.max_commanded_N >= 10.0 * _HARD_CLIPPING.max_force_N, run.max_commanded_N
    assert np.linalg.norm(run.robot_force_N) <= _HARD_CLIPPING.max_force_N + 1e-9
    assert run.max_port_mismatch_W <= 1e-9, run.max_port_mismatch_W
    assert run.min_channel_energy_J >= -1e-9
    assert min(run.min_master_view_J, run.min_slave_view_J) >= -1e-9
    assert run.passive, run.verdict_reasons


def test_the_port_ledger_catches_a_wave_formed_from_the_unclipped_force(
    robot: RobotModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The negative control: a slave that forms its wave from the force the wave asked for
    (what it did before), not the one applied, breaks the port's ledger by watts."""

    def finish_with_the_asked_force(self: TeleopSlave, applied: np.ndarray | None) -> None:
        pending = self._pending
        if pending is None:
            return
        self._pending = None
        now_s, coupling, damping = pending
        felt = np.zeros(3) if applied is None else applied[:3]
        exerted = np.array([felt[axis] + damping[axis] for axis in range(self.axes)])
        tick = self.wave.send(now_s, coupling, coupling.force)
        self.last_exchange = SlaveExchange(tick, exerted, coupling.force)
        self.outgoing = self.slave_signer.sign(tick.packet)

    monkeypatch.setattr(TeleopSlave, "finish", finish_with_the_asked_force)
    assert run_teleop_arm(_HARD_CLIPPING, robot).max_port_mismatch_W > 1.0
