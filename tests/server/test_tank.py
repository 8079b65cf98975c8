"""The tank's gates meet the paper's Table I exactly, and are continuous."""

from __future__ import annotations

import numpy as np
import pytest

from pds.server.control.smooth_step import smooth_step
from pds.server.control.tank import TankParameters, flow_gates, update_level

PARAMS = TankParameters(capacity_J=10.0, band_J=1.0)
Z_BAND = 1e-4
S_BAR = PARAMS.capacity_J


def test_smooth_step_is_quintic_with_flat_ends() -> None:
    assert smooth_step(-1.0) == 0.0
    assert smooth_step(0.0) == 0.0
    assert smooth_step(1.0) == 1.0
    assert smooth_step(2.0) == 1.0
    assert smooth_step(0.5) == pytest.approx(0.5)
    h = 1e-6
    for r in (0.0, 1.0):
        slope = (smooth_step(r + h) - smooth_step(r - h)) / (2 * h)
        assert abs(slope) < 1e-5


@pytest.mark.parametrize("s", [S_BAR - 1.0, S_BAR, S_BAR + 0.5, 100.0])
def test_alpha_is_zero_when_full(s: float) -> None:
    """Zero at s̄ (Table I), and already a band δ below it (see the tank module)."""
    for z in (-1.0, -1e-5, 0.0, 1e-5, 1.0):
        assert flow_gates(z, s, PARAMS, Z_BAND).alpha == 0.0


@pytest.mark.parametrize("s", [-1.0, -1e-9, 0.0])
@pytest.mark.parametrize("z", [0.0, 1e-9, 1e-5, 1.0, 100.0])
def test_beta_s_is_zero_when_empty_and_draining(s: float, z: float) -> None:
    gates = flow_gates(z, s, PARAMS, Z_BAND)
    assert gates.beta_s == 0.0
    assert gates.beta_r == 0.0


@pytest.mark.parametrize("s", [S_BAR, S_BAR + 1e-9, 20.0])
@pytest.mark.parametrize("z", [0.0, -1e-9, -1e-5, -1.0, -100.0])
def test_beta_s_is_zero_when_full_and_filling(s: float, z: float) -> None:
    assert flow_gates(z, s, PARAMS, Z_BAND).beta_s == 0.0


def test_gates_are_within_unit_interval_and_beta_r_dominates() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20_000):
        s = rng.uniform(-1.0, S_BAR + 1.0)
        z = rng.choice([-1.0, 1.0]) * 10 ** rng.uniform(-7, 1)
        gates = flow_gates(float(z), float(s), PARAMS, Z_BAND)
        for value in gates:
            assert 0.0 <= value <= 1.0
        if z >= 0.0:
            assert gates.beta_r == gates.beta_s
        else:
            assert gates.beta_r >= gates.beta_s


def test_gates_are_one_away_from_the_bands() -> None:
    for s in (1.0, 5.0, 8.0):
        for z in (-1.0, 0.0, 1.0):
            assert flow_gates(z, s, PARAMS, Z_BAND) == (1.0, 1.0, 1.0)


def test_gates_are_continuous_in_z_and_s() -> None:
    """No jump larger than the step size allows, across z = 0 and both band edges."""
    h = 1e-9
    points = [(0.0, s) for s in np.linspace(-0.5, S_BAR + 0.5, 201)]
    points += [(z, s) for z in np.linspace(-3e-4, 3e-4, 61) for s in (0.0, 0.5, 9.5, S_BAR)]
    for z, s in points:
        here = flow_gates(z, s, PARAMS, Z_BAND)
        for dz, ds in ((h, 0.0), (-h, 0.0), (0.0, h), (0.0, -h)):
            there = flow_gates(z + dz, s + ds, PARAMS, Z_BAND)
            assert max(abs(a - b) for a, b in zip(here, there, strict=True)) < 1e-3


def test_level_update_keeps_bounds_and_reports_overflow_and_deficit() -> None:
    assert update_level(9.5, 1.0, PARAMS) == (S_BAR, pytest.approx(0.5), 0.0)
    assert update_level(0.2, -0.5, PARAMS) == (0.0, 0.0, pytest.approx(0.3))
    assert update_level(4.0, 1.0, PARAMS) == (5.0, 0.0, 0.0)
