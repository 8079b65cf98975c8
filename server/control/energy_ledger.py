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


class HeldTorques(NamedTuple):
    """The torque components a controller applied for one period, all (n,) [N·m].

    Attributes:
        conservative: Sum of the conservative components (gravity compensation included).
        potential_J: Their total potential at the start of the period [J]; gravity compensation
            τ_g = ∂V_g/∂q contributes −V_g.
        tank_damping: DS damping whose dissipated work feeds the tank.
        fill_gate: α at the start of the period.
        routed: Tank-routed components.
        routed_shares: β_s/β_R of each routed component (the share of its work the tank pays).
        dissipative: Other damping.
        active: Components with no passivity guarantee.
        clipping: Applied torque minus the unclipped command.
    """

    conservative: FloatArray
    potential_J: float
    tank_damping: FloatArray
    fill_gate: float
    routed: tuple[FloatArray, ...]
    routed_shares: tuple[float, ...]
    dissipative: FloatArray
    active: FloatArray
    clipping: FloatArray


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
    spring_generation = (
        float(held.conservative @ displacement) + potential_after_J - held.potential_J
    )
    damping_dissipation = -float(held.tank_damping @ displacement)
    other_dissipation = -float(held.dissipative @ displacement)
    active_work = float(held.active @ displacement) + float(held.clipping @ displacement)
    routed_work = [float(torque @ displacement) for torque in held.routed]

    if not has_tank:
        return PeriodEnergy(
            tank_change_J=0.0,
            dissipated_J=damping_dissipation + other_dissipation,
            generated_J=spring_generation + active_work + sum(routed_work),
        )
    stored = held.fill_gate * damping_dissipation
    paid = sum(share * work for share, work in zip(held.routed_shares, routed_work, strict=True))
    # Work a routed term took out of the robot beyond what the tank stored (β_R > β_s, z < 0)
    # is dissipated, like the share (1 − α) of the damping.
    routed_loss = sum(
        (share - 1.0) * work for share, work in zip(held.routed_shares, routed_work, strict=True)
    )
    return PeriodEnergy(
        tank_change_J=stored - paid - spring_generation - active_work,
        dissipated_J=damping_dissipation - stored + other_dissipation + routed_loss,
        generated_J=0.0,
    )


def zero_torques(dof: int) -> HeldTorques:
    """The held torques of a controller that has not acted yet."""
    zero = np.zeros(dof)
    return HeldTorques(zero, 0.0, zero, 0.0, (), (), zero, zero, zero)
