"""Passivity over a delayed network: a remote stiff spring (K_h = 1000 N/m) from a moving hand to
the end effector, rendered from state that is 50–200 ms old, on seeded random networks.

The controller side is the node's own session code (`SessionTable`, `SessionForcePort`) as the
control loop's virtual port, on MuJoCo in lockstep (`pds.clients.bench.port`). Undefended (the
session only observes), the loop gains energy the hand never put in and the audit says so;
defended (the session enforces), the same scenario stays passive."""

from __future__ import annotations

import numpy as np
import pytest

from pds.clients.bench.port import SpringScenario, run_spring
from pds.server.control.robot_model import RobotModel


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


def _network(seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    delay = float(rng.uniform(0.05, 0.2))
    return {
        "delay_s": delay,
        "jitter_s": float(rng.uniform(0.0, 0.2)) * delay,
        "loss": float(rng.uniform(0.0, 0.1)),
    }


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_the_undefended_spring_makes_energy_and_fails_the_audit_the_defended_one_holds(
    seed: int, robot: RobotModel
) -> None:
    network = _network(seed)
    undefended = run_spring(
        SpringScenario(passivity="observe", seconds=4.0, seed=seed, **network), robot
    )
    defended = run_spring(
        SpringScenario(passivity="enforce", seconds=4.0, seed=seed, **network), robot
    )

    # Undefended: the port delivers many times what the hand put in, the arm shakes, and the
    # audit flags it.
    assert undefended.made_by_network_J > 5.0 * undefended.energy_in_J, network
    assert not undefended.passive
    assert any("the network made energy" in r for r in undefended.verdict_reasons)
    # Defended: no more than the hand put in, within the audit's tolerance, and the arm's
    # energy bounded: no growth from one second to the last.
    assert defended.passive, (network, defended.verdict_reasons)
    assert defended.delivered_J <= defended.energy_in_J + 0.05
    assert defended.interventions > 0
    assert defended.peak_kinetic_J < 0.5 * undefended.peak_kinetic_J
    kinetic = np.asarray(defended.kinetic_J)
    assert kinetic[3000:].max() <= 1.5 * kinetic[1000:2000].max() + 0.05


def test_without_delay_the_layer_stays_out_of_the_way(robot: RobotModel) -> None:
    """Transparency: on a perfect network the enforcing session tracks the hand as the
    undefended one does and intervenes on almost no tick."""
    plain = run_spring(SpringScenario(passivity="observe", delay_s=0.0, seconds=3.0), robot)
    enforced = run_spring(SpringScenario(passivity="enforce", delay_s=0.0, seconds=3.0), robot)
    assert plain.passive and enforced.passive
    assert enforced.tracking_p50_m == pytest.approx(plain.tracking_p50_m, rel=0.05)
    assert enforced.interventions < 0.01 * 3000
