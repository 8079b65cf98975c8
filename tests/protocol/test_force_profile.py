"""ForceProfile: the shape of each profile, determinism, clipping and timing metadata."""

from __future__ import annotations

import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pds.protocol.force_profile import (
    RANDOM_COMPONENTS,
    ForceProfile,
    TwoPortSpring,
    _splitmix64,
    random_components,
)
from pds.protocol.perturbation import RandomSpec, parse_perturbation

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "perturbations"
X0 = np.array([0.5, 0.0, 0.5])
V0 = np.zeros(3)


def _profile(*profiles: dict[str, Any], max_force_n: float = 100.0) -> ForceProfile:
    """A ForceProfile from raw profile dicts."""
    return ForceProfile(
        parse_perturbation({"profiles": list(profiles), "max_force_n": max_force_n})
    )


def _force(fp: ForceProfile, t: float, x: np.ndarray = X0, v: np.ndarray = V0) -> np.ndarray:
    """The force part of the wrench [N]."""
    return fp.wrench(t, x, v)[:3]


def _samples(fp: ForceProfile, t0: float, t1: float, dt: float = 1e-4) -> np.ndarray:
    """Forces on a grid, shape (n, 3) [N]."""
    return np.array([_force(fp, t) for t in np.arange(t0, t1, dt)])


def _max_jump(forces: np.ndarray) -> float:
    """Largest change in norm between consecutive samples [N]."""
    return float(np.max(np.linalg.norm(np.diff(forces, axis=0), axis=1)))


RANDOM: dict[str, Any] = {
    "type": "random",
    "start_s": 0.5,
    "end_s": 3.5,
    "seed": 7,
    "max_force": 20.0,
    "bandwidth_hz": 2.0,
}


# ---------------------------------------------------------------------------------------------
# Shapes.


def test_wrench_is_a_fresh_six_vector_with_zero_torque() -> None:
    fp = _profile({"type": "step", "start_s": 0.0, "end_s": 1.0, "force": [1, 2, 3]})
    w = fp.wrench(0.5, X0, V0)
    assert w.shape == (6,)
    assert w.dtype == np.float64
    np.testing.assert_array_equal(w, [1, 2, 3, 0, 0, 0])
    w[:] = 99.0
    np.testing.assert_array_equal(fp.wrench(0.5, X0, V0), [1, 2, 3, 0, 0, 0])


def test_no_profiles_is_zero_everywhere() -> None:
    fp = _profile()
    for t in (0.0, 1.0, 1e6):
        np.testing.assert_array_equal(fp.wrench(t, X0, V0), np.zeros(6))
        assert not fp.active(t)
    assert fp.end_time_s == 0.0


def test_step_values_and_window() -> None:
    fp = _profile({"type": "step", "start_s": 1.0, "end_s": 2.5, "force": [0, 15, 0]})
    for t in (0.0, 0.999, 2.5, 3.0):
        np.testing.assert_array_equal(_force(fp, t), [0, 0, 0])
    for t in (1.0, 1.7, 2.4999):
        np.testing.assert_array_equal(_force(fp, t), [0, 15, 0])
    assert fp.end_time_s == 2.5
    assert [fp.active(t) for t in (0.99, 1.0, 2.49, 2.5)] == [False, True, True, False]


def test_half_sine_impulse() -> None:
    fp = _profile({"type": "impulse", "start_s": 1.0, "duration_s": 0.05, "force": [-40, 0, 0]})
    np.testing.assert_allclose(_force(fp, 1.0), [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(_force(fp, 1.025), [-40, 0, 0], atol=1e-9)
    np.testing.assert_allclose(_force(fp, 1.0125), [-40 * math.sin(math.pi / 4), 0, 0])
    np.testing.assert_array_equal(_force(fp, 1.05), [0, 0, 0])
    np.testing.assert_array_equal(_force(fp, 0.99), [0, 0, 0])
    forces = _samples(fp, 0.99, 1.06, 1e-5)
    assert _max_jump(forces) < 40 * math.pi / 0.05 * 1e-5 * 1.01  # |dF/dt| ≤ F π / T
    impulse = float(np.sum(forces[:, 0]) * 1e-5)
    assert impulse == pytest.approx(-2 / math.pi * 40 * 0.05, rel=1e-3)
    assert fp.end_time_s == pytest.approx(1.05)


def test_rectangular_impulse() -> None:
    fp = _profile(
        {
            "type": "impulse",
            "start_s": 1.0,
            "duration_s": 0.1,
            "force": [0, 0, 5],
            "shape": "rectangular",
        }
    )
    np.testing.assert_array_equal(_force(fp, 1.0), [0, 0, 5])
    np.testing.assert_array_equal(_force(fp, 1.0999), [0, 0, 5])
    np.testing.assert_array_equal(_force(fp, 1.1), [0, 0, 0])


def test_ramp_trapezoid() -> None:
    fp = _profile(
        {
            "type": "ramp",
            "start_s": 1.0,
            "rise_s": 0.5,
            "hold_s": 1.0,
            "fall_s": 0.5,
            "force": [0, 0, -10],
        }
    )
    expected = {0.9: 0.0, 1.0: 0.0, 1.25: -5.0, 1.5: -10.0, 2.0: -10.0, 2.75: -5.0, 3.0: 0.0}
    for t, fz in expected.items():
        np.testing.assert_allclose(_force(fp, t), [0, 0, fz], atol=1e-12, err_msg=f"t={t}")
    assert _max_jump(_samples(fp, 0.9, 3.1)) < 10 / 0.5 * 1e-4 * 1.01  # slope ≤ 20 N/s
    assert fp.end_time_s == pytest.approx(3.0)


def test_ramp_with_zero_rise_jumps() -> None:
    fp = _profile(
        {"type": "ramp", "start_s": 1.0, "rise_s": 0, "hold_s": 1, "fall_s": 1, "force": [2, 0, 0]}
    )
    np.testing.assert_array_equal(_force(fp, 0.9999), [0, 0, 0])
    np.testing.assert_array_equal(_force(fp, 1.0), [2, 0, 0])
    np.testing.assert_allclose(_force(fp, 2.5), [1, 0, 0])


def test_hand_spring_linear_hand() -> None:
    k, d = 200.0, 10.0
    fp = _profile(
        {
            "type": "hand_spring",
            "start_s": 1.0,
            "end_s": 4.0,
            "stiffness": k,
            "damping": d,
            "hand_start": [0.5, 0.0, 0.5],
            "hand_velocity": [0.0, 0.05, 0.0],
            "max_force": 1000.0,
        }
    )
    x = np.array([0.5, 0.01, 0.49])
    v = np.array([0.0, 0.02, -0.01])
    for t in (1.0, 2.0, 3.9):
        hand = np.array([0.5, 0.05 * (t - 1.0), 0.5])
        np.testing.assert_allclose(_force(fp, t, x, v), k * (hand - x) - d * v, atol=1e-12)
    np.testing.assert_array_equal(_force(fp, 0.5, x, v), [0, 0, 0])
    np.testing.assert_array_equal(_force(fp, 4.0, x, v), [0, 0, 0])
    assert fp.end_time_s == 4.0
    assert fp.active(2.0)
    # At rest on the hand point, the force is zero but the profile is active.
    np.testing.assert_array_equal(_force(fp, 1.0, np.array([0.5, 0.0, 0.5]), V0), [0, 0, 0])


def test_hand_spring_waypoints_are_interpolated_and_held() -> None:
    fp = _profile(
        {
            "type": "hand_spring",
            "start_s": 0.0,
            "end_s": 10.0,
            "stiffness": 100.0,
            "damping": 0.0,
            "waypoints": [
                {"t_s": 1.0, "position": [0.0, 0.0, 0.0]},
                {"t_s": 2.0, "position": [0.1, 0.0, 0.0]},
                {"t_s": 4.0, "position": [0.1, 0.2, 0.0]},
            ],
            "max_force": 1000.0,
        }
    )
    origin = np.zeros(3)
    expected = {
        0.5: [0.0, 0.0, 0.0],
        1.5: [5.0, 0.0, 0.0],
        2.0: [10.0, 0.0, 0.0],
        3.0: [10.0, 10.0, 0.0],
        9.0: [10.0, 20.0, 0.0],
    }
    for t, f in expected.items():
        np.testing.assert_allclose(_force(fp, t, origin), f, atol=1e-12, err_msg=f"t={t}")


def test_hand_spring_is_clipped_to_its_max_force() -> None:
    fp = _profile(
        {
            "type": "hand_spring",
            "start_s": 0.0,
            "end_s": 1.0,
            "stiffness": 1000.0,
            "damping": 0.0,
            "hand_start": [1.0, 1.0, 0.0],
            "max_force": 25.0,
        }
    )
    f = _force(fp, 0.5, np.zeros(3))
    assert np.linalg.norm(f) == pytest.approx(25.0)
    np.testing.assert_allclose(f / np.linalg.norm(f), [1 / math.sqrt(2), 1 / math.sqrt(2), 0])


def test_hand_spring_rejects_wrong_state_shape() -> None:
    fp = _profile(
        {
            "type": "hand_spring",
            "start_s": 0.0,
            "end_s": 1.0,
            "stiffness": 1.0,
            "damping": 0.0,
            "hand_start": [0, 0, 0],
            "max_force": 1.0,
        }
    )
    with pytest.raises(ValueError, match=r"position: expected shape \(3,\), got \(2,\)"):
        fp.wrench(0.5, np.zeros(2), V0)
    with pytest.raises(ValueError, match=r"velocity: expected shape \(3,\)"):
        fp.wrench(0.5, X0, np.zeros((3, 1)))


# ---------------------------------------------------------------------------------------------
# Random.


def test_splitmix64_reference_values() -> None:
    # First two outputs of SplitMix64 seeded with 0 (Vigna's reference implementation).
    expected = [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4]
    assert _splitmix64(0, 2) == [(z >> 11) * 2.0**-53 for z in expected]


def test_random_components_in_band() -> None:
    spec = RandomSpec.model_validate(RANDOM)
    omega, phase, amplitude = random_components(spec)
    assert omega.shape == phase.shape == amplitude.shape == (3, RANDOM_COMPONENTS)
    frequency = omega / (2 * math.pi)
    assert np.all((frequency >= 0.1 * 2.0) & (frequency < 2.0))
    assert np.all((phase >= 0) & (phase < 2 * math.pi))
    assert np.all((amplitude >= 0.5) & (amplitude < 1.0))
    assert len(np.unique(omega)) == omega.size


def test_random_is_deterministic_for_a_seed_and_independent_of_call_pattern() -> None:
    times = list(np.arange(0.0, 4.0, 0.0137))
    a = _profile(RANDOM)
    forward = np.array([_force(a, t) for t in times])
    b = _profile(RANDOM)  # rebuilt from the same seed
    shuffled = times[:]
    random.Random(3).shuffle(shuffled)
    by_time = {t: _force(b, t) for t in shuffled}
    np.testing.assert_array_equal(forward, np.array([by_time[t] for t in times]))
    # One isolated call equals the same instant inside a sweep.
    c = _profile(RANDOM)
    np.testing.assert_array_equal(_force(c, times[150]), forward[150])
    assert np.linalg.norm(forward, axis=1).max() > 1.0


def test_random_different_seeds_differ() -> None:
    times = np.arange(0.5, 3.5, 0.01)
    seven = np.array([_force(_profile(RANDOM), t) for t in times])
    eight = np.array([_force(_profile({**RANDOM, "seed": 8}), t) for t in times])
    assert np.max(np.abs(seven - eight)) > 1.0


def test_random_window_peak_and_smoothness() -> None:
    fp = _profile(RANDOM)
    for t in (0.0, 0.4999, 3.5, 5.0):
        np.testing.assert_array_equal(_force(fp, t), [0, 0, 0])
    np.testing.assert_allclose(_force(fp, 0.5), [0, 0, 0], atol=1e-12)  # faded in from zero
    forces = _samples(fp, 0.4, 3.6, 1e-3)
    norms = np.linalg.norm(forces, axis=1)
    assert norms.max() <= 20.0 + 1e-9
    assert norms.max() > 0.99 * 20.0  # scaled to reach max_force
    # Continuous: |dF/dt| of a 2 Hz signal of peak 20 N is a few hundred N/s at most.
    assert _max_jump(forces) < 1.0
    assert fp.end_time_s == 3.5


def test_random_is_band_limited() -> None:
    spec = {**RANDOM, "start_s": 0.0, "end_s": 40.0, "fade_s": 2.0}
    fp = _profile(spec)
    dt = 0.01
    forces = _samples(fp, 0.0, 40.0, dt)
    spectrum = np.abs(np.fft.rfft(forces, axis=0)) ** 2
    frequency = np.fft.rfftfreq(len(forces), dt)
    above = spectrum[frequency > 1.5 * 2.0].sum()
    assert above / spectrum.sum() < 1e-3


def test_random_without_fade_jumps_at_the_edges() -> None:
    fp = _profile({**RANDOM, "fade_s": 0.0})
    assert np.linalg.norm(_force(fp, 0.5)) > 0.0


# ---------------------------------------------------------------------------------------------
# Sum, global clip, timing.


def test_profiles_sum_and_global_clip() -> None:
    a = {"type": "step", "start_s": 0.0, "end_s": 2.0, "force": [30, 0, 0]}
    b = {"type": "step", "start_s": 1.0, "end_s": 3.0, "force": [0, 40, 0]}
    fp = _profile(a, b, max_force_n=100.0)
    np.testing.assert_array_equal(_force(fp, 1.5), [30, 40, 0])
    clipped = _profile(a, b, max_force_n=25.0)
    np.testing.assert_allclose(_force(clipped, 1.5), [15, 20, 0])
    np.testing.assert_array_equal(_force(clipped, 0.5), [25, 0, 0])
    np.testing.assert_array_equal(_force(clipped, 2.5), [0, 25, 0])
    assert clipped.end_time_s == 3.0
    assert [clipped.active(t) for t in (-0.1, 0.0, 2.9, 3.0)] == [False, True, True, False]


def test_end_time_is_the_last_window_end() -> None:
    fp = _profile(
        {"type": "impulse", "start_s": 5.0, "duration_s": 0.2, "force": [1, 0, 0]},
        RANDOM,
        {"type": "step", "start_s": 0.0, "end_s": 1.0, "force": [1, 0, 0]},
    )
    assert fp.end_time_s == pytest.approx(5.2)
    assert not fp.active(4.0)
    assert fp.active(5.1)


def test_non_finite_time_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"t: expected a finite time"):
        _profile(RANDOM).wrench(float("nan"), X0, V0)


def test_example_files_build_and_behave() -> None:
    expected_end = {
        "none.yaml": 0.0,
        "push_then_release.yaml": 2.5,
        "impulse.yaml": 1.05,
        "ramp.yaml": 3.0,
        "hand_spring.yaml": 3.0,
        "random.yaml": 3.5,
    }
    for name, end in expected_end.items():
        fp = ForceProfile.load(EXAMPLES / name)
        assert fp.end_time_s == pytest.approx(end), name
        norms = np.linalg.norm(_samples(fp, 0.0, end + 0.5, 1e-3), axis=1)
        assert norms.max() <= fp.max_force_n
        np.testing.assert_array_equal(fp.wrench(end + 0.1, X0, V0), np.zeros(6))
    push = ForceProfile.load(EXAMPLES / "push_then_release.yaml")
    np.testing.assert_array_equal(_force(push, 1.0), [0, 15, 0])
    np.testing.assert_array_equal(_force(push, 2.5), [0, 0, 0])


def _hand_spring(**overrides: Any) -> dict[str, Any]:
    spring = {
        "type": "hand_spring",
        "start_s": 0.0,
        "end_s": 2.0,
        "stiffness": 400.0,
        "damping": 0.0,
        "hand_start": [0.1, 0.0, 0.0],
        "hand_velocity": [0.0, 0.2, 0.0],
        "max_force": 30.0,
    }
    return spring | overrides


def test_a_two_port_spring_reports_the_storage_at_the_grab_then_the_hands_work() -> None:
    spring = TwoPortSpring(_profile(_hand_spring()))
    # Taken hold of 0.1 m away: 40 N unclipped, so ½ F_max²/K + F_max (e − F_max/K) clipped.
    spring.update(0.0, np.zeros(3), np.zeros(3))
    knee = 30.0 / 400.0
    assert spring.energy_in_J == pytest.approx(0.5 * 30.0 * knee + 30.0 * (0.1 - knee))
    before = spring.energy_in_J
    # The hand moves along y, perpendicular to the 30 N along x: no work.
    spring.update(0.1, np.zeros(3), np.zeros(3))
    assert spring.energy_in_J == pytest.approx(before)


def test_undelayed_the_spring_delivers_no_more_than_the_hand_put_in() -> None:
    """A 2 kg point mass on the spring, stepped at 1 kHz with the force of the current state:
    Σ F·Δx up to each step ≤ E_in as reported at the step (which books the hand's work over the
    period just ended)."""
    spring = TwoPortSpring(_profile(_hand_spring(damping=5.0, hand_start=[0.0, 0.0, 0.0])))
    x, v, delivered, dt = np.zeros(3), np.zeros(3), 0.0, 1e-3
    for k in range(1500):
        force = spring.update(k * dt, x, v)[:3]
        assert delivered <= spring.energy_in_J + 1e-12
        v_next = v + dt * force / 2.0
        step = 0.5 * dt * (v + v_next)
        delivered += float(force @ step)
        x, v = x + step, v_next
    assert spring.energy_in_J > 0.05


def test_a_force_source_is_not_a_two_port() -> None:
    push = {"type": "step", "start_s": 0.0, "end_s": 1.0, "force": [0.0, 5.0, 0.0]}
    with pytest.raises(ValueError, match="exactly one hand_spring profile, got \\['step'\\]"):
        TwoPortSpring(_profile(push))
