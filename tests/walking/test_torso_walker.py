"""The biped with a torso: its strike, built from the conserved momenta, is the compass gait's
when the torso weighs nothing; its swing keeps the energy when the PD is off; and on level
ground, with the symmetry law and the torso PD, it has a stable limit cycle, which the same
start without the law does not reach."""

from __future__ import annotations

import numpy as np

from pds.protocol.walkers import load_walker_profile
from pds.server.walking import torso_walker as torso
from pds.server.walking.compass_gait import CompassGait

LEGS = CompassGait.from_profile(load_walker_profile())
SLOPE = np.radians(3.0)
START = np.array([0.271, SLOPE, -1.092, -0.377, 0.0])


def test_with_a_weightless_torso_the_strike_is_the_compass_gaits() -> None:
    walker = torso.TorsoWalker(LEGS, 1e-9, 0.4, 0.0, 0.0, 0.0)
    after = walker.impact(np.array([-0.3, 0.2, 0.05, -1.2, -0.5, 0.3]))
    compass = LEGS.impact(np.array([-0.3, 0.2, -1.2, -0.5]))
    np.testing.assert_allclose(after[[0, 1, 3, 4]], compass, atol=1e-7)
    assert after[2] == 0.05  # the torso's angle is kept


def test_the_swing_keeps_the_energy_with_the_pd_off() -> None:
    walker = torso.TorsoWalker(LEGS, 10.0, 0.4, 0.0, 0.0, 0.0)
    state = np.array([0.2, -0.2, 0.1, -1.0, -0.3, 0.2])
    energy = float(walker.energy(state))
    for _ in range(300):
        state = torso.rk4_step(walker, state, torso.STEP_S)
    assert abs(float(walker.energy(state)) - energy) < 1e-8 * abs(energy)


def test_on_level_ground_it_has_a_stable_limit_cycle_and_needs_the_law() -> None:
    walker = torso.level_walker(LEGS, SLOPE)
    gait = torso.find_torso_gait(walker, START)
    assert gait.residual < 1e-9 and gait.stable and 0.5 < gait.period_s < 1.0
    image, duration = torso.step_map(walker, gait.z)
    assert duration == gait.period_s
    assert image is not None and np.linalg.norm(image - gait.z) < 1e-9
    unaided = torso.TorsoWalker(
        LEGS, walker.torso_mass_kg, walker.torso_length_m, walker.lean_rad,
        walker.kp_Nm_per_rad, walker.kd_Nms_per_rad,
    )  # fmt: skip
    first, _ = torso.step_map(unaided, START)
    assert first is not None
    second, _ = torso.step_map(unaided, first)
    assert second is None  # it falls in its second step
