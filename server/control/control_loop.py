"""One control tick, for every way of running the controller (DESIGN.md, "the tick").

`ControlLoop.step` is what each tick does, whoever drives it: the lockstep simulation and the
1 kHz node both call it, then write `record.torque` to their backend and step it.

    kinematics and dynamics at (q, q̇)
    → the last period's port work (the virtual force port, and a simulator's disturbance)
    → a pending task switch, gain change or resume, made if the tank can pay what it adds
    → the control law (or the safe hold)
    → the virtual force port: its wrench F is added to the command as Jᵀ F
    → the energy audit

Three kinds of external force reach the arm, and all are audited as supplied energy:

- **the virtual force port** (a remote user's push, a teleoperator): the loop adds Jᵀ F to the
  commanded torque, within what the torque bound leaves beside the controller's own torque.
  It needs nothing of the backend, so it works on a real arm;
- **a disturbance** (a physical push in simulation): the simulator applies it, and reports
  the joint torque it exerted over the last period with the state it reads
  (`MeasuredState.disturbance_torque`). A real arm reports none: a real push is not metered;
- **contacts** with the surroundings (a rack, a table) in simulation: the simulator reports
  their work over the last period (`MeasuredState.contact_work_J`, from its contact forces).
  The surroundings are a port like a hand: what they give back of what the arm put in is
  theirs, not the controller's.

The first two are held constant over the period, so their work is exactly τᵀΔq; the contacts'
is the simulator's measure (docs/energy-audit.md, "Contacts").

A simulated arm's joint friction is metered too, and booked as dissipation of its own, never as
supplied: the simulator reports its mean torque over the last period with the state
(`MeasuredState.friction_torque`), and the audit books its work τ̄_fᵀΔq (docs/energy-audit.md).
"""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple, Protocol

import numpy as np

from pds.protocol.task import TaskSpec
from pds.server.control import tick_kernel
from pds.server.control.controller_terms import Command, EnergyState
from pds.server.control.energy_audit import AuditSample, EnergyAudit
from pds.server.control.factory import build_controller
from pds.server.control.passive_ds import PassiveDSController
from pds.server.control.robot_model import FloatArray, RobotKinematics, RobotModel
from pds.server.control.switching import SWITCH_MARGIN_J, SwitchCost, switch_cost
from pds.server.control.task_space import TaskSpaceController

HOLD_DAMPING_NMS_PER_RAD = 5.0
"""Joint damping of the safe hold [N·m·s/rad]."""

Mode = Literal["running", "holding", "fault"]

VirtualForcePort = Callable[[RobotKinematics, FloatArray, FloatArray, float], FloatArray | None]
"""Called once a tick with the tick's kinematics, q, q̇ and time [s]: the wrench [fx, fy, fz,
mx, my, mz] at the end effector in world axes [N, N·m] to add to the command, or None."""


class MeasuredState(Protocol):
    """What the loop reads of the robot at the start of a tick (a backend's `JointState`)."""

    @property
    def q(self) -> FloatArray: ...

    @property
    def dq(self) -> FloatArray: ...

    @property
    def disturbance_torque(self) -> FloatArray | None:
        """Joint torque of a disturbance the backend applied, held over the last period
        [N·m]; None when it applied none or cannot tell."""
        ...

    @property
    def friction_torque(self) -> FloatArray | None:
        """Mean joint torque of the simulated arm's friction over the last period [N·m]; None
        without friction, or when the backend cannot tell."""
        ...

    @property
    def contact_work_J(self) -> float | None:
        """The work the simulated arm's contacts did on it over the last period [J]; None when
        nothing touched it, or when the backend cannot tell."""
        ...

    @property
    def external_wrench(self) -> FloatArray | None:
        """The surroundings' wrench on the arm through contact, world axes about the end
        effector [N, N·m], as sensed; None when the robot senses none or cannot tell."""
        ...


@dataclass(frozen=True)
class Change:
    """A task switch, gain change or resume, built and ready to be made.

    Attributes:
        verb: "task", "gains" or "resume".
        task: The task it makes active.
        controller: Its controller, built for `task`.
        carries_motion: The same DS and orientation as the running task (a gain change, a
            resume): the spring targets, the damping basis and the schedule clock carry over.
    """

    verb: str
    task: TaskSpec
    controller: TaskSpaceController
    carries_motion: bool


class SwitchAttempt(NamedTuple):
    """What trying a change on a tick came to.

    Attributes:
        made: Whether the change was made.
        cost_J: The storage it adds (paid from the tank when made) [J].
        tank_J: The tank level it was checked against [J].
    """

    made: bool
    cost_J: float
    tank_J: float


class TickRecord(NamedTuple):
    """One tick, as the loop computed it.

    Attributes:
        time_s: Controller time [s].
        q, dq: The state read [rad, rad/s].
        kin: Kinematics and dynamics at (q, dq).
        torque: The joint torque to write for the coming period [N·m]: the controller's (or
            the hold's) plus the virtual force port's.
        controller_torque: The controller's (or the hold's) part of it [N·m].
        command: The law's command (None in the hold or a fault).
        virtual_wrench: The virtual port's wrench as applied (scaled by `virtual_scale`), or
            None.
        virtual_torque: Jᵀ F of it [N·m], or None.
        virtual_scale: The share of the port's wrench the torque bound let through (1: all).
        port_work_J: The work the external forces (contacts included) did over the last
            period [J].
        friction_work_J: The work the arm's joint friction did over the last period (≤ 0) [J].
        kinetic_J: ½ q̇ᵀ M q̇ [J].
        energy: The controller's (or the hold's) energy state.
        sample: The audit's sample of the tick.
        attempt: What trying the given change came to, or None when none was given.
        fault: The reason, on the tick the loop entered a fault; else None.
        ds_velocity: The active task DS's f(x) at the end effector [m/s].
    """

    time_s: float
    q: FloatArray
    dq: FloatArray
    kin: RobotKinematics
    torque: FloatArray
    controller_torque: FloatArray
    command: Command | None
    virtual_wrench: FloatArray | None
    virtual_torque: FloatArray | None
    virtual_scale: float
    port_work_J: float
    friction_work_J: float
    kinetic_J: float
    energy: EnergyState
    sample: AuditSample
    attempt: SwitchAttempt | None
    fault: str | None
    ds_velocity: FloatArray


def headroom_scale(torque: FloatArray, added: FloatArray, bound: FloatArray) -> float:
    """The largest s in [0, 1] with |torque + s·added| ≤ bound on every joint (torque itself
    within the bound): how much of an added torque the bound lets through."""
    moving = added != 0.0
    if not moving.any():
        return 1.0
    room = bound[moving] - np.sign(added[moving]) * torque[moving]
    limits = np.maximum(room, 0.0) / np.abs(added[moving])
    return float(min(1.0, limits.min()))


class ControlLoop:
    """The controller of one robot, its energy audit and its virtual force port, one tick at a
    time.

    Args:
        robot: The controller's model of the robot.
        task: The task to run from the start.
        period_s: Control period [s].
        virtual_port: Where the virtual force comes from (None: no virtual force).
        contain_faults: A law that raises or returns a non-finite torque puts the loop in the
            safe hold (the service's choice: never crash); False re-raises (a simulation run
            fails loudly).
        start_held: Start in the safe hold, until a resume.
    """

    def __init__(
        self,
        robot: RobotModel,
        task: TaskSpec,
        period_s: float,
        virtual_port: VirtualForcePort | None = None,
        contain_faults: bool = True,
        start_held: bool = False,
    ) -> None:
        self.robot = robot
        self.period_s = period_s
        self.task = task
        self.controller: TaskSpaceController = build_controller(task, robot.joint_limits, period_s)
        self.audit = EnergyAudit(self.controller.tank_capacity_J)
        self.mode: Mode = "running"
        self.fault: str | None = None
        self.fault_traceback: str | None = None
        self.virtual_port = virtual_port
        self._contain_faults = contain_faults
        self._hold_energy: EnergyState | None = None
        self._previous_q: FloatArray | None = None
        self._held_virtual_torque: FloatArray | None = None
        if start_held:
            self.hold()

    @property
    def energy(self) -> EnergyState:
        """The energy state the audit sees now (the hold's while holding)."""
        return self._hold_energy or self.controller.energy_state()

    def hold(self) -> None:
        """Safe hold from the next tick: gravity compensation and joint damping. The tank keeps
        its level; the task's potential leaves the storage (nothing acts on it any more)."""
        if self.mode == "running":
            self._hold_energy = self.controller.energy_state()._replace(potential_J=0.0)
            self.mode = "holding"

    def enter_fault(self, reason: str) -> None:
        """Fault: the safe hold for good (the backend or the law failed)."""
        self.mode = "fault"
        self.fault = reason
        self._hold_energy = None

    def hold_torque(self, kin: RobotKinematics, dq: FloatArray) -> FloatArray:
        """Gravity compensation and joint damping, within the torque and torque-rate limits of
        the controller (whose rate state it keeps current, for a resume)."""
        return self.controller.hold_torque(kin, HOLD_DAMPING_NMS_PER_RAD * dq)

    def step(self, state: MeasuredState, time_s: float, change: Change | None = None) -> TickRecord:
        """One tick at `state`, trying `change` if given (see the module docstring)."""
        q, dq = state.q, state.dq
        kin = self.robot.compute(q, dq)
        port_work = 0.0
        friction_work = 0.0
        previous_q = self._previous_q
        disturbance = state.disturbance_torque
        friction = state.friction_torque
        held = self._held_virtual_torque
        if previous_q is not None and (
            disturbance is not None or held is not None or friction is not None
        ):
            displacement = q - previous_q
            if disturbance is not None:
                port_work = float(disturbance.dot(displacement))
            if held is not None:
                port_work += float(held.dot(displacement))
            if friction is not None:
                friction_work = float(friction.dot(displacement))
        self._previous_q = q
        contact_work = state.contact_work_J
        if contact_work is not None:
            port_work += contact_work

        attempt: SwitchAttempt | None = None
        command: Command | None = None
        fault_now: str | None = None
        if self.mode != "fault":
            try:
                gravity_potential = self.robot.gravity_potential(q)
                if self.mode == "running":
                    # Settled first: a change is checked, and paid, against the tank as it is.
                    self.controller.settle(kin, q, gravity_potential, time_s)
                if change is not None:
                    attempt = self._attempt(change, kin, q, time_s)
                if self.mode == "running":
                    if self.controller.contact is not None:
                        self.controller.sense_wrench(state.external_wrench)
                    command = self.controller.compute(kin, q, dq, gravity_potential, time_s)
                    law_torque = command.torque
                    # A command the limits did not change met every bound, which no NaN or
                    # infinity does (they take the limits' path, and come out clipped). Else:
                    # τᵀτ is finite exactly when every entry is (a finite torque is within the
                    # bound, far from overflowing the squares).
                    if command.clipped and not math.isfinite(law_torque.dot(law_torque)):
                        raise FloatingPointError("non-finite joint torque")
            except Exception as err:  # any failure of the law or a change: hold, never crash
                if not self._contain_faults:
                    raise
                self.fault_traceback = traceback.format_exc()
                fault_now = f"controller error: {type(err).__name__}: {err}"
                self.enter_fault(fault_now)
                command = None
        if command is not None:
            controller_torque = command.torque
            energy = self.controller.energy_state()
        else:
            controller_torque = self.hold_torque(kin, dq)
            energy = self._hold_energy or self.controller.energy_state()._replace(potential_J=0.0)

        virtual_wrench, virtual_torque, virtual_scale = self._virtual(
            kin, q, dq, time_s, controller_torque
        )
        torque = controller_torque if virtual_torque is None else controller_torque + virtual_torque
        self._held_virtual_torque = virtual_torque

        kinetic = tick_kernel.kinetic_energy(kin.mass_matrix, dq)
        sample = self.audit.record(kinetic, energy, port_work, friction_work)
        # tuple.__new__(T, values): the NamedTuple T(*values) at 40 % of the cost of calling T,
        # whose __new__ is a Python function.
        return tuple.__new__(
            TickRecord,
            (
                time_s,
                q,
                dq,
                kin,
                torque,
                controller_torque,
                command,
                virtual_wrench,
                virtual_torque,
                virtual_scale,
                port_work,
                friction_work,
                kinetic,
                energy,
                sample,
                attempt,
                fault_now,
                self.controller.ds_velocity(kin, time_s),
            ),
        )

    def _virtual(
        self,
        kin: RobotKinematics,
        q: FloatArray,
        dq: FloatArray,
        time_s: float,
        controller_torque: FloatArray,
    ) -> tuple[FloatArray | None, FloatArray | None, float]:
        """The virtual port's wrench, scaled so that the torque written stays within the
        controller's torque bound; the joint torque it adds, Jᵀ F of it; and the scale.

        The scale is uniform, so the torque stays Jᵀ of a wrench and a session's budget books
        exactly what it did. The torque-rate bound is not applied to it: a wrench that jumps
        is a torque that jumps, as a physical push is. (The sessions' watchdog ramps a silent
        one out; a hardware driver enforces its arm's own rate limit.)
        """
        port = self.virtual_port
        if port is None or self.mode == "fault":
            return None, None, 1.0
        wrench = port(kin, q, dq, time_s)
        if wrench is None:
            return None, None, 1.0
        added = kin.jacobian.T @ wrench
        scale = headroom_scale(controller_torque, added, self.controller.torque_bound)
        if scale < 1.0:
            wrench = scale * wrench
            added *= scale
        return wrench, added, scale

    def _attempt(
        self, change: Change, kin: RobotKinematics, q: FloatArray, time_s: float
    ) -> SwitchAttempt:
        """Make `change` if the tank can pay the storage it adds; after a hold, resume with a
        λ_1 the tank affords if the task's own is too dear."""
        candidate = change.controller
        if self._hold_energy is not None:
            if change.carries_motion:
                # Before the cost: the carried spring targets are part of the new potential.
                candidate.continue_motion_of(self.controller)
            cost = candidate.potential_at(kin, q, time_s)
            margin = SWITCH_MARGIN_J + candidate.first_period_charge_J(kin)
            level = self._hold_energy.tank_J
            if cost + margin > level and isinstance(candidate, PassiveDSController):
                # Far from the attractor after a hold the task's potential can exceed the
                # tank: resume with a λ_1 the tank affords; it climbs back as the arm closes in.
                budget = max(level - 2 * margin, 0.0)
                cost = candidate.fit_potential(kin, q, time_s, budget)
            affordable = SwitchCost(cost, margin).affordable(level)
        else:
            offer = switch_cost(self.controller, candidate, kin, q, time_s, change.carries_motion)
            cost, level = offer.cost_J, self.controller.energy_state().tank_J
            affordable = offer.affordable(level)
        if affordable:
            if self._hold_energy is not None:
                candidate.resume_from(self.controller, max(cost, 0.0))
                self._hold_energy = None
                self.mode = "running"
            else:
                candidate.take_over_from(self.controller, cost)
            self.controller = candidate
            self.audit.tank_capacity_J = candidate.tank_capacity_J
            self.task = change.task
        return SwitchAttempt(affordable, cost, level)
