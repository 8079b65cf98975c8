"""The compass gait's hybrid model, checked against physics rather than against itself: the
swing phase keeps its energy, the strike conserves the two angular momenta it must and loses
kinetic energy, the strike is located on the guard to its tolerance, and the passive gait of
Goswami et al.'s walker at 3° is a stable fixed point of the step-to-step map."""

from __future__ import annotations

import numpy as np
import pytest

from pds.protocol.walkers import WalkerProfileError, load_walker_profile
from pds.server.walking import gait_analysis as analysis
from pds.server.walking import hybrid
from pds.server.walking.compass_gait import CompassGait

PROFILE = load_walker_profile()
MODEL = CompassGait.from_profile(PROFILE)
SLOPE = PROFILE.slope_rad
GUESS = np.array([0.2, -1.0, -0.4])


@pytest.fixture(scope="module")
def gait() -> analysis.Gait:
    return analysis.find_gait(MODEL, SLOPE, GUESS)


def test_the_profile_is_the_papers_walker_and_bad_ones_are_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    assert (PROFILE.hip_mass_kg, PROFILE.leg_mass_kg, PROFILE.a_m, PROFILE.b_m) == (
        10.0,
        5.0,
        0.5,
        0.5,
    )
    assert PROFILE.slope_deg == 3.0 and "Goswami" in PROFILE.source
    with pytest.raises(WalkerProfileError, match="no walker profile 'nope'; known: goswami1998"):
        load_walker_profile("nope")
    bad = tmp_path / "bad.yaml"
    bad.write_text(PROFILE.model_dump_json().replace('"leg_mass_kg":5.0', '"leg_mass_kg":-5.0'))
    with pytest.raises(WalkerProfileError, match="leg_mass_kg"):
        load_walker_profile(bad)


def test_the_swing_phase_keeps_the_energy_and_the_strike_lands_on_the_guard(
    gait: analysis.Gait,
) -> None:
    result = hybrid.take_step(
        MODEL, analysis.full_state(gait.z, SLOPE), SLOPE, keep_trajectory=True
    )
    assert result.ok.all() and result.trajectory is not None
    energy = MODEL.energy(result.trajectory[:, 0])
    assert np.ptp(energy) < 1e-8 * abs(energy[0])
    assert abs(float(MODEL.guard(result.before, SLOPE)[0])) < 1e-10
    assert result.before[0, 0] < result.before[0, 1]  # the swing foot ahead


def test_the_strike_conserves_the_angular_momenta_and_loses_kinetic_energy(
    gait: analysis.Gait,
) -> None:
    """Computed from the point masses, independently of the impact's matrices: about the
    striking foot for the whole walker, and about the hip for the leg that leaves the ground."""
    before = hybrid.take_step(MODEL, analysis.full_state(gait.z, SLOPE), SLOPE).before
    after = MODEL.impact(before)
    foot = MODEL.points(before)["swing_foot"]
    assert MODEL.angular_momentum(after, np.zeros((1, 2))) == pytest.approx(
        MODEL.angular_momentum(before, foot), rel=1e-12
    )
    pre, post = MODEL.points(before), MODEL.points(after)
    # The leaving leg: before, the stance leg's mass; after, the swing leg's; about the hip.
    r_pre = pre["stance_mass"] - pre["hip"]
    v_pre = pre["stance_mass_velocity"]
    r_post = post["swing_mass"] - post["hip"]
    v_post = post["swing_mass_velocity"]
    h_pre = r_pre[:, 0] * v_pre[:, 1] - r_pre[:, 1] * v_pre[:, 0]
    h_post = r_post[:, 0] * v_post[:, 1] - r_post[:, 1] * v_post[:, 0]
    assert h_post == pytest.approx(h_pre, rel=1e-12)
    # The striking foot stops: after the strike it is the stance foot, its hip's velocity is
    # the new stance leg's rotation only.
    assert MODEL.kinetic(after[:, :2], after[:, 2:]) < MODEL.kinetic(before[:, :2], before[:, 2:])


def test_on_the_limit_cycle_the_strikes_loss_is_the_potential_gained(gait: analysis.Gait) -> None:
    """The talk's account of a passive gait: the kinetic energy lost at impact equals the
    potential energy gained in the step (the drop of the stance foot)."""
    before = hybrid.take_step(MODEL, analysis.full_state(gait.z, SLOPE), SLOPE).before
    after = MODEL.impact(before)
    lost = float(
        (MODEL.kinetic(before[:, :2], before[:, 2:]) - MODEL.kinetic(after[:, :2], after[:, 2:]))[0]
    )
    drop = gait.step_length_m * np.sin(SLOPE)
    gained = MODEL.total_mass_kg * PROFILE.gravity_m_per_s2 * drop
    assert lost == pytest.approx(gained, rel=1e-8)


def test_the_passive_gait_is_a_stable_fixed_point(gait: analysis.Gait) -> None:
    assert gait.residual < analysis.NEWTON_TOLERANCE and gait.newton_steps <= 10
    assert gait.stable and np.max(np.abs(gait.multipliers)) < 0.7
    image, duration, ok = analysis.step_map(MODEL, gait.z, SLOPE)
    assert ok.all() and np.linalg.norm(image[0] - gait.z) < 1e-9
    assert duration[0] == pytest.approx(gait.period_s)
    assert 0.5 < gait.period_s < 1.0 and 0.3 < gait.step_length_m < 0.8
    # A perturbed start walks back to it.
    states, _, alive = hybrid.walk(
        MODEL, analysis.full_state(gait.z + np.array([0.0, 0.05, 0.1]), SLOPE), SLOPE, 25
    )
    assert alive.all()
    assert np.linalg.norm(analysis.reduced(states[-1][0]) - gait.z) < 1e-4


def test_newton_fails_loudly_from_a_start_that_falls() -> None:
    with pytest.raises(analysis.GaitError, match="fell"):
        analysis.find_gait(MODEL, SLOPE, np.array([0.2, 0.5, 3.0]))
