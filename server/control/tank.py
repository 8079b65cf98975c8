"""The energy tank s of the passive-DS controller: the scalar gates α, β_s, β_R of Table I and the
discrete-time update that keeps 0 ≤ s ≤ s̄.

Gates (S is the quintic smooth step, δ the band width in s [J], ε_e and ε_f the widths of the
switches in z, near empty and near full):

    α(s)     = 1 − S((s − s̄ + 2δ)/δ)                         fill from damping, off near full
    a(z, s)  = 1 − S((z + ε_e)/ε_e) · (1 − S(s/δ))           0 when empty and z ≥ 0
    b(z, s)  = 1 − S((ε_f − z)/ε_f) · S((s − s̄ + δ)/δ)       0 when full and z ≤ 0
    b_R(z,s) = b(z, s) for z ≥ 0; 1 − S((s − s̄ + δ)/δ)·(1 − S(−z/ε_f)) for z < 0
    β_s = a·b,   β_R = a·b_R

so that (paper, Table I): α = 0 for s ≥ s̄; β_s = 0 for s ≤ 0, z ≥ 0 and for s ≥ s̄, z ≤ 0;
β_R = β_s for z ≥ 0 and β_R ≥ β_s for z < 0; all continuous and within [0, 1]. Away from the
bands (δ ≤ s ≤ s̄ − 2δ) every gate is 1, as in the paper. δ ≤ s̄/3 keeps the bands apart.

Why α stops filling a band below the top: Table I and continuity force β_R(0, s̄) = 0, so a
tank at s̄ mutes f_R whenever z passes through 0 — each time a hand holding the arm reverses its
velocity, for instance, which makes the force flicker. Dissipation therefore fills the tank only
up to s̄ − δ; the band [s̄ − δ, s̄] is reached only by energy the f_R port itself returns (z < 0),
or by starting there (s(0) = s̄, as in the paper).

Why two widths in z. Near empty, switching f_R off lowers z (the push along f_R stops), which
switches it on again: a negative-feedback loop through the robot's velocity that chatters at
the control rate unless the switch is wide (ε_e). Near full the loop is positive — applying f_R
raises z and leaves the switch — so the switch can be narrow, ε_f = 10⁻³ ε_e; a wide one would
needlessly mute f_R whenever a full tank meets a small z (Table I forces β_R(0, s̄) = 0).
"""

from __future__ import annotations

from typing import NamedTuple

from pds.server.control.smooth_step import smooth_step

FULL_SIDE_BAND_RATIO = 1e-3
"""ε_f / ε_e: the switch near a full tank is this much narrower than near an empty one."""


class TankGates(NamedTuple):
    """The flow gates at one tick (dimensionless, in [0, 1])."""

    alpha: float
    beta_s: float
    beta_r: float


class TankParameters(NamedTuple):
    """Tank shape: capacity_J = s̄ [J]; band_J = δ [J], the width of the smooth steps."""

    capacity_J: float
    band_J: float


_OPEN_GATES = TankGates(1.0, 1.0, 1.0)  # every flow open: the gates away from both bands


def _between_bands(s: float, params: TankParameters) -> bool:
    """Whether δ ≤ s ≤ s̄ − 2δ, where every gate is 1 whatever z.

    The tests are those of `flow_gates`' smooth steps at their flat ends, S(r) = 0 for r ≤ 0 and
    1 for r ≥ 1, with the same roundings: s/δ ≥ 1 exactly when s ≥ δ, and α's argument is ≤ 0
    exactly when its numerator is (which also puts the full side's below 0).
    """
    capacity, band = params
    return s >= band and s - capacity + 2.0 * band <= 0.0


def flow_gates(z: float, s: float, params: TankParameters, z_band: float) -> TankGates:
    """α(s), β_s(z, s), β_R(z, s) for the port flow z and tank level s [J].

    z is ẋᵀf_R [m²/s²] for the DS port (or a power [W] for another port) and `z_band` = ε_e > 0
    is the width of the switch near empty, in the same unit. It must be wide enough that the
    switch is not a high-gain loop through the robot's velocity: the DS port uses ε_e = c‖f_R‖²
    (see PassiveDSController).
    """
    if _between_bands(s, params):
        return _OPEN_GATES  # the smooth steps below would all be at their flat ends
    capacity, band = params
    full = smooth_step((s - capacity + band) / band)
    empty = 1.0 - smooth_step(s / band)
    alpha = 1.0 - smooth_step((s - capacity + 2.0 * band) / band)
    # Away from a band its switch in z is multiplied by 0, so it is not evaluated (the gate is
    # exactly 1 either way): the usual tick, mid-tank, evaluates three smooth steps, not six.
    a = b = b_r = 1.0
    if empty != 0.0:
        eps_empty = z_band
        a = 1.0 - smooth_step((z + eps_empty) / eps_empty) * empty
    if full != 0.0:
        eps_full = FULL_SIDE_BAND_RATIO * z_band
        b = 1.0 - smooth_step((eps_full - z) / eps_full) * full
        b_r = b if z >= 0.0 else 1.0 - full * (1.0 - smooth_step(-z / eps_full))
    # tuple.__new__(T, values): the NamedTuple T(*values) at 40 % of the cost of calling T (whose
    # __new__ is a Python function); once a tick, or more.
    return tuple.__new__(TankGates, (alpha, a * b, a * b_r))


class TankStep(NamedTuple):
    """Energy bookkeeping of one tank update [J]."""

    level_J: float
    overflow_J: float
    deficit_J: float


def update_level(s: float, change_J: float, params: TankParameters) -> TankStep:
    """s ← s + change, kept in [0, s̄].

    What would overflow s̄ is dissipated (it leaves the system: passivity is kept). What would
    take s below 0 is a deficit: energy that was spent but could not be paid, which the energy
    audit shows as a passivity residual. The gates make both rare and tiny.
    """
    level = s + change_J
    capacity = params.capacity_J
    if level > capacity:  # tuple.__new__: see flow_gates
        return tuple.__new__(TankStep, (capacity, level - capacity, 0.0))
    if level < 0.0:
        return tuple.__new__(TankStep, (0.0, 0.0, -level))
    return tuple.__new__(TankStep, (level, 0.0, 0.0))
