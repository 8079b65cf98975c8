"""Passive task switches and gain changes: what one costs the tank, and when it may be made.

A switch replaces the running controller's potential P_old(x) by the candidate's P_new(x) at the
current state. The tank pays the difference (or takes a refund), so the storage W = T + P + s is
continuous across the switch. It is made once the tank holds the cost plus a margin for what the
candidate's first period may draw: the running controller has settled its last period first, so
the tank is as it really is (see docs/service.md). Both the 1 kHz node and lockstep simulation
decide with these functions.
"""

from __future__ import annotations

from typing import NamedTuple

from pds.protocol.task import TaskSpec
from pds.server.control.dynamical_system import FloatArray
from pds.server.control.robot_model import RobotKinematics
from pds.server.control.task_space import TaskSpaceController

SWITCH_MARGIN_J = 1e-3
"""Fixed part of a switch's margin [J], beyond the cost and the first period's draw."""


class SwitchCost(NamedTuple):
    """What a switch would take from the tank at the current state [J].

    Attributes:
        cost_J: P_new(x) − P_old(x); negative for a refund.
        margin_J: What the tank must hold beyond the cost: a fixed 1 mJ plus the most the
            candidate's first period can draw (λ_1 |ẋᵀ f_R| Δt for a passive DS).
    """

    cost_J: float
    margin_J: float

    def affordable(self, tank_J: float) -> bool:
        """Whether a tank at `tank_J` can pay the switch now."""
        return self.cost_J <= 0.0 or self.cost_J + self.margin_J <= tank_J


def carries_motion(running: TaskSpec, candidate: TaskSpec) -> bool:
    """Whether `candidate` continues `running`'s motion: the same DS, DS frame and orientation
    (a gain change, a resume), so that it keeps the spring targets, the damping basis and the
    schedule clock."""
    return (candidate.ds, candidate.ds_frame, candidate.orientation) == (
        running.ds,
        running.ds_frame,
        running.orientation,
    )


def switch_cost(
    running: TaskSpaceController,
    candidate: TaskSpaceController,
    kin: RobotKinematics,
    q: FloatArray,
    time_s: float,
    carries: bool,
) -> SwitchCost:
    """The cost of switching from `running` (settled at this tick) to `candidate` here.

    With `carries`, `candidate` first takes over `running`'s spring targets: they are part of
    its potential."""
    if carries:
        candidate.continue_motion_of(running)
    cost = candidate.potential_at(kin, q, time_s) - running.energy_state().potential_J
    return SwitchCost(cost, SWITCH_MARGIN_J + candidate.first_period_charge_J(kin))
