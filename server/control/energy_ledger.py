"""Exact discrete-time energy bookkeeping of one control period.

A controller's torque is held constant over a period (zero-order hold), so the work each torque
component does in that period is exactly `τᵀ(q_next − q)`, whatever the robot did in between.
The controller splits its torque into components of known energetic role:

* conservative: gradients of potentials P (DS part λ_1 f_C, posture and orientation springs,
  workspace walls) and gravity compensation. Held constant over a period, a spring does slightly
  more work than its potential loses (an explicit spring is active); that small generation,
  `τ_Cᵀ Δq + ΔP`, is what the tank pays (or, without a tank, what the audit reports);
* tank damping: the DS damping −Dẋ, whose dissipated work α of is stored in the tank;
* tank-routed: non-conservative terms (β_R λ_1 f_R, the posture projection), debited from the
  tank by the share β_s/β_R of their work, as in the paper's eq. 7;
* dissipative: other damping, whose work only leaves the system;
  a damping torque held over a period can still do positive work (the velocity turns within the
  period): that work is generated, and is paid from the tank like the springs' (or reported as
  generated without one), never booked as negative dissipation;
* active: terms with no passivity guarantee (the baseline's feed-forward, a bypassed tank);
* clipping: the difference the torque and torque-rate limits made to the command.

With a tank, everything that is not provably dissipative is paid from it, so in discrete time
ΔW ≤ (work of the external forces) holds up to what the tank could not pay (its deficit) and the
simulator's own integration error, both of which the energy audit exposes.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

CONSERVATIVE, DISSIPATIVE, TANK_DAMPING, ACTIVE, ROUTED = range(5)
"""Rows of `HeldTorques.components`, one per role; the tank-routed components take the rows
from ROUTED on. The order is that of the sum the command is, so summing the rows adds them in
the same order."""


class HeldTorques(NamedTuple):
    """The torque components a controller applied for one period [N·m].

    Attributes:
        components: The command split by role, one row each, shape (ROUTED + len(routed_shares),
            n): CONSERVATIVE, the sum of the conservative components (gravity compensation
            included); DISSIPATIVE, other damping; TANK_DAMPING, the DS damping whose dissipated
            work feeds the tank; ACTIVE, components with no passivity guarantee; then one row per
            tank-routed component. Their sum is the command.
        potential_J: The conservative components' total potential at the start of the period
            [J]; gravity compensation τ_g = ∂V_g/∂q contributes −V_g.
        fill_gate: α at the start of the period.
        routed_shares: β_s/β_R of each routed row (the share of its work the tank pays).
        clipping: Applied torque minus the unclipped command, (n,), or None when the limits
            did not change the command (its work is then exactly 0).
    """

    components: FloatArray
    potential_J: float
    fill_gate: float
    routed_shares: tuple[float, ...]
    clipping: FloatArray | None


class PeriodEnergy(NamedTuple):
    """Energy of one period [J], from the held torques and the displacement Δq.

    Attributes:
        tank_change_J: What the tank must gain (negative: pay) to keep the loop passive.
        dissipated_J: Energy that left the system through damping (before any tank overflow).
        generated_J: Energy the controller generated that nothing paid for (tankless controllers,
            or a tank-bypassing one); with a tank this is 0 and the debt is in tank_change_J.
    """

    tank_change_J: float
    dissipated_J: float
    generated_J: float


def settle_period(
    held: HeldTorques, displacement: FloatArray, potential_after_J: float, has_tank: bool
) -> PeriodEnergy:
    """Account one period: held torques, Δq = q_next − q [rad] and the potential at q_next [J]."""
    works = held.components.dot(displacement).tolist()
    spring_generation = works[CONSERVATIVE] + potential_after_J - held.potential_J
    damping_dissipation = max(-works[TANK_DAMPING], 0.0)
    other_dissipation = max(-works[DISSIPATIVE], 0.0)
    # Positive work of a held damping torque: generated, not dissipated.
    damping_generation = max(works[TANK_DAMPING], 0.0) + max(works[DISSIPATIVE], 0.0)
    active_work = works[ACTIVE] + damping_generation
    if held.clipping is not None:
        active_work += float(held.clipping @ displacement)

    if not has_tank:
        return PeriodEnergy(
            tank_change_J=0.0,
            dissipated_J=damping_dissipation + other_dissipation,
            generated_J=spring_generation + active_work + sum(works[ROUTED:]),
        )
    stored = held.fill_gate * damping_dissipation
    paid = routed_loss = 0.0
    for row, share in enumerate(held.routed_shares, ROUTED):
        work = works[row]
        if work > 0.0:
            # Energy a routed term put into the robot is paid in full, whatever its gates: held
            # over a period, its power can change sign from the one the gates were set for.
            paid += work
        else:
            # Work it took out of the robot beyond what the tank stored (β_R > β_s, z < 0) is
            # dissipated, like the share (1 − α) of the damping.
            kept = min(share, 1.0)
            paid += kept * work
            routed_loss += (kept - 1.0) * work
    # tuple.__new__(T, values): the NamedTuple T(*values) at 40 % of the cost of calling T (whose
    # __new__ is a Python function); once a tick, or more.
    return tuple.__new__(
        PeriodEnergy,
        (
            stored - paid - spring_generation - active_work,
            damping_dissipation - stored + other_dissipation + routed_loss,
            0.0,
        ),
    )


def zero_torques(dof: int) -> HeldTorques:
    """The held torques of a controller that has not acted yet."""
    return HeldTorques(np.zeros((ROUTED, dof)), 0.0, 0.0, (), None)
