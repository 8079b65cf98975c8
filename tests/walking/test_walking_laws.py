"""The talk's claims, as numbers: the controlled-symmetry law u_A makes the walker walk on any
slope with the passive gait of 3° in slope-relative coordinates, and maps the basin slice onto
the passive one; without it the same walker stops on level ground. Total energy shaping makes
S = ½ (E∘Φ − E_ref)² decay within a step as Ṡ = −2k‖q̇‖²S."""

from __future__ import annotations

import numpy as np
import pytest

from pds.protocol.walkers import load_walker_profile
from pds.server.walking import gait_analysis as analysis
from pds.server.walking import hybrid, laws, study
from pds.server.walking.compass_gait import CompassGait

PROFILE = load_walker_profile()
MODEL = CompassGait.from_profile(PROFILE)
PASSIVE_SLOPE = PROFILE.slope_rad
SYMMETRY = laws.symmetry(MODEL, PASSIVE_SLOPE)


@pytest.fixture(scope="module")
def passive() -> analysis.Gait:
    return analysis.find_gait(MODEL, PASSIVE_SLOPE, np.array([0.2, -1.0, -0.4]))


def _shift(slope: float) -> np.ndarray:
    """z on `slope` with the same slope-relative angles as on the passive gait's."""
    return np.array([PASSIVE_SLOPE - slope, 0.0, 0.0])


@pytest.mark.parametrize("degrees", [0.0, 6.0, 1.5], ids=["level", "steeper", "gentler"])
def test_the_controlled_gait_is_the_passive_one_in_slope_relative_coordinates(
    passive: analysis.Gait, degrees: float
) -> None:
    slope = np.radians(degrees)
    controlled = analysis.find_gait(MODEL, slope, passive.z + _shift(slope), SYMMETRY)
    np.testing.assert_allclose(controlled.z, passive.z + _shift(slope), atol=1e-9)
    assert controlled.period_s == pytest.approx(passive.period_s, abs=1e-9)
    np.testing.assert_allclose(
        np.sort(np.abs(controlled.multipliers)), np.sort(np.abs(passive.multipliers)), atol=1e-6
    )


def test_without_the_law_the_walker_stops_on_level_ground(passive: analysis.Gait) -> None:
    """The negative control: the passive gait's start, on level ground, without u_A."""
    start = analysis.full_state(passive.z + _shift(0.0), 0.0)
    _, _, alive = hybrid.walk(MODEL, start, 0.0, 12)
    assert not alive.any()
    _, _, controlled = hybrid.walk(MODEL, start, 0.0, 12, SYMMETRY)
    assert controlled.all()


def test_the_basin_slice_maps_onto_the_passive_one(passive: analysis.Gait) -> None:
    first = passive.z[1] + np.linspace(-0.6, 0.6, 9)
    second = passive.z[2] + np.linspace(-1.5, 1.5, 9)
    reference = analysis.basin_slice(MODEL, passive, (1, 2), first, second, steps=15)
    level = analysis.find_gait(MODEL, 0.0, passive.z + _shift(0.0), SYMMETRY)
    mapped = analysis.basin_slice(MODEL, level, (1, 2), first, second, steps=15, control=SYMMETRY)
    assert 0 < reference.converged.sum() < reference.converged.size
    np.testing.assert_array_equal(mapped.converged, reference.converged)


def test_on_a_slope_that_varies_step_by_step_the_law_keeps_walking(passive: analysis.Gait) -> None:
    """Rolling ground, level to 6° and back over 40 steps: with u_A (the slope of each step
    known) the walker walks all 40 steps, near the passive gait in angles relative to the
    ground ahead; without it, the same walker falls where the ground flattens."""
    slopes = study.varying_slopes(40)
    controlled = study._varying_walk(MODEL, passive, slopes, SYMMETRY)
    assert controlled["steps_walked"] == 40
    assert controlled["largest_relative_deviation"] < 0.1
    alone = study._varying_walk(MODEL, passive, slopes, None)
    assert alone["steps_walked"] < 20


def test_energy_shaping_makes_the_storage_decay_within_a_step(passive: analysis.Gait) -> None:
    gain = 0.05
    shaping = laws.energy_shaping(MODEL, PASSIVE_SLOPE, passive.energy_J, gain)
    start = analysis.full_state(passive.z + _shift(0.0) + np.array([0.0, 0.15, 0.05]), 0.0)
    result = hybrid.take_step(MODEL, start, 0.0, shaping, keep_trajectory=True)
    assert result.ok.all() and result.trajectory is not None
    states = result.trajectory[:, 0]
    energy = laws.shaped_energy(MODEL, states, np.zeros(len(states)), PASSIVE_SLOPE)
    storage = 0.5 * (energy - passive.energy_J) ** 2
    speed2 = (states[:, 2:] ** 2).sum(axis=1)
    integral = np.concatenate(([0.0], np.cumsum(0.5 * (speed2[1:] + speed2[:-1]) * hybrid.STEP_S)))
    predicted = storage[0] * np.exp(-2.0 * gain * integral)
    assert storage[-1] < 0.95 * storage[0]
    np.testing.assert_allclose(storage, predicted, rtol=1e-3)
    # Without the shaping term the storage is constant in the step (the passive swing).
    plain = hybrid.take_step(MODEL, start, 0.0, SYMMETRY, keep_trajectory=True).trajectory
    assert plain is not None
    kept = laws.shaped_energy(MODEL, plain[:, 0], np.zeros(len(plain)), PASSIVE_SLOPE)
    assert np.ptp(kept) < 1e-7
