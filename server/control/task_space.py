"""What every end-effector controller here shares: gravity compensation, orientation damping (or
an orientation spring), a passive nullspace posture, passive safety terms, torque limits and the
exact energy bookkeeping of each period.

Torque of one tick (J = [J_p; J_ω] the end-effector Jacobian, world-aligned):

    τ = g(q) + J_pᵀ F + J_ωᵀ m + τ_posture,   then torque and torque-rate limits,

with F from the subclass's DS law plus a workspace wall −k(x − clip(x)) and overspeed damping,
m = −D_ω ω − K_ω R log(R_dᵀR), and the posture in the dynamically consistent nullspace
N = I − Jᵀ J̄ᵀ, J̄ = M⁻¹Jᵀ(J M⁻¹ Jᵀ)⁻¹:

    τ_posture = N(−K_q (q − q_d)) − N D_q Nᵀ q̇
              = −K_q (q − q_d)  +  JᵀJ̄ᵀ K_q (q − q_d)  −  N D_q Nᵀ q̇.

The first term is a joint spring (conservative, potential ½‖q − q_d‖²_K), the last is damping
(N D Nᵀ ⪰ 0), and the middle, which keeps the spring out of the task, is the non-conservative
part: a controller with a tank routes it through the tank, gated like f_R.

The torque limits are in `torque_limits`; the tick's typed results (`TaskForces`, `Command`,
`EnergyState`) in `controller_terms`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from pds.protocol.task import LimitsSpec, OrientationSpec, PostureSpec
from pds.server.control import tick_kernel
from pds.server.control.controller_terms import (
    Command,
    EnergyState,
    EnergyTotals,
    TaskForces,
    Vector3,
)
from pds.server.control.ds_contact import ContactForce
from pds.server.control.dynamical_system import DynamicalSystem, FloatArray
from pds.server.control.energy_ledger import (
    CONSERVATIVE,
    DISSIPATIVE,
    ROUTED,
    HeldTorques,
)
from pds.server.control.robot_model import JointLimits, RobotKinematics
from pds.server.control.rotations import quaternion_wxyz_to_matrix
from pds.server.control.tank import FULL_SIDE_BAND_RATIO, TankParameters, update_level
from pds.server.control.torque_limits import saturation_scale, torque_bounds

# The torque-rate bound is kept while the tank can pay this share of its level for what meeting
# it is predicted to cost over the period; beyond it the rate bound yields (see `compute`).
_LIMIT_CHARGE_SHARE = 0.5

# Width of the smooth switch of the posture port's gates in its power P = τᵀq̇ [W], per (N·m)²
# of the projection torque τ: proportional to ‖τ‖², like the DS port, so that the switch is
# never a high-gain loop through the joint velocity; and its floor [W].
_POSTURE_BAND_PER_NM2 = 0.05
_POSTURE_BAND_FLOOR_W = 1e-6


def joint_limit_zone_excess(q: FloatArray, low_rad: FloatArray, high_rad: FloatArray) -> FloatArray:
    """How far each joint is inside its limit zone [rad]: q − clip(q, low, high), where
    [low, high] is the range with the zone taken off both ends (0 outside the zones)."""
    return q - np.clip(q, low_rad, high_rad)


class _PotentialTerms(NamedTuple):
    """The controller potential at a state [J], and the errors of the springs in it."""

    potential_J: float
    posture_error: FloatArray | None
    rotation_error: FloatArray | None
    wall_offset: Vector3 | None
    zone_excess: FloatArray | None


def _log_rotation(rotation: FloatArray) -> FloatArray:
    return np.asarray(pin.log3(rotation))


def _offset_from_box(position: FloatArray, low: list[float], high: list[float]) -> list[float]:
    """x − clip(x, low, high), the offset of the point x [m] from the box [low, high] (0 inside)."""
    return [x - min(max(x, lo), hi) for x, lo, hi in zip(position.tolist(), low, high, strict=True)]


class TaskSpaceController(ABC):
    """Base of the end-effector controllers: subclasses give the DS law, this does the rest.

    Args:
        orientation: Rotational damping / spring.
        posture: Nullspace posture; its target defaults to the first configuration seen.
        limits: Torque, torque-rate, speed, workspace and joint-limit-zone limits.
        joint_limits: The robot's per-joint torque bounds (used unless `limits` tightens them),
            its torque-rate bound (the smaller of it and the task's applies) and its joint
            ranges (for the joint-limit zone).
        period_s: Control period [s] (for the torque-rate limit).
        tank: Tank parameters and initial level [J], or None for a tankless controller.
    """

    def __init__(
        self,
        orientation: OrientationSpec,
        posture: PostureSpec,
        limits: LimitsSpec,
        joint_limits: JointLimits,
        period_s: float,
        tank: tuple[TankParameters, float] | None,
    ) -> None:
        torque_limits = joint_limits.torque_Nm
        self._orientation = orientation
        self._posture = posture
        self._limits = limits
        self._torque_bound = torque_bounds(limits, torque_limits)
        self._period_s = period_s
        # The task's rate bound, within the robot's (a task cannot ask for more than the
        # drives allow; the task's default, 1000 N·m/s, stands where the robot has none).
        rate = min(limits.torque_rate_Nm_per_s, joint_limits.torque_rate_Nm_per_s)
        self._rate_bound = rate * period_s
        self._target_rotation: FloatArray | None = (
            quaternion_wxyz_to_matrix(orientation.target_quaternion_wxyz)
            if orientation.target_quaternion_wxyz is not None
            else None
        )
        self._posture_target: FloatArray | None = (
            np.asarray(posture.target_q_rad, dtype=float)
            if posture.target_q_rad is not None
            else None
        )
        if self._posture_target is not None and self._posture_target.size != torque_limits.size:
            raise ValueError(
                f"posture.target_q_rad: need {torque_limits.size} joint values, "
                f"got {self._posture_target.size}"
            )
        self._negative_torque_bound = -self._torque_bound
        # A spring of zero stiffness adds exactly nothing to the potential or the torque, so
        # the tick skips it.
        self._posture_stiffness = posture.stiffness_Nm_per_rad
        self._rotation_stiffness = orientation.stiffness_Nm_per_rad
        workspace = limits.workspace
        self._wall_stiffness = workspace.stiffness_N_per_m if workspace is not None else 0.0
        self._box: tuple[list[float], list[float]] | None = (
            ([float(v) for v in workspace.min_m], [float(v) for v in workspace.max_m])
            if workspace is not None and self._wall_stiffness > 0.0
            else None
        )
        zone = limits.joint_limit_zone
        self._zone_stiffness = zone.stiffness_Nm_per_rad
        self._zone_damping = zone.damping_Nms_per_rad
        # The range with the zone taken off both ends; a joint narrower than two zones gets
        # its zone from the middle of its range.
        middle = 0.5 * (joint_limits.position_min_rad + joint_limits.position_max_rad)
        self._zone_low = np.minimum(joint_limits.position_min_rad + zone.width_rad, middle)
        self._zone_high = np.maximum(joint_limits.position_max_rad - zone.width_rad, middle)
        self._uses_zone = self._zone_stiffness > 0.0 or self._zone_damping > 0.0

        self._uses_nullspace = (
            posture.stiffness_Nm_per_rad > 0.0 or posture.damping_Nms_per_rad > 0.0
        )
        self._orientation_damping = orientation.damping_Nms_per_rad
        self._nullspace_damping = posture.damping_Nms_per_rad
        # With a tank, the posture spring's projection is routed through it in a row of its own.
        self._routes_posture = tank is not None and posture.stiffness_Nm_per_rad > 0.0
        self._torque_map = tick_kernel.TorqueMap(
            self._wall_stiffness,
            self._orientation_damping,
            limits.max_speed_m_per_s,
            limits.overspeed_damping_Ns_per_m,
            self._posture_stiffness,
            self._zone_stiffness,
            self._zone_damping,
            self._nullspace_damping if self._uses_nullspace else None,
            self._rate_bound,
            self._torque_bound,
        )
        self._tank_params = tank[0] if tank is not None else None
        self._tank_level = tank[1] if tank is not None else 0.0
        self._held: HeldTorques | None = None
        self._previous_q: FloatArray | None = None
        self._previous_torque: FloatArray | None = None
        self._applied_torque: FloatArray | None = None  # the torque before the last command
        self.last_saturation_scale = 1.0
        self._settled_s: float | None = None
        # A switch is paid at the first settle after it, from the previous controller's tank
        # level and potential, kept here meanwhile: the new potential is then the one after this
        # controller's first gain step (a schedule's), so the tank pays the whole change at once.
        self._offered_potential_J = 0.0
        self._switch_basis: tuple[float, float] | None = None
        self._settled_terms: tuple[_PotentialTerms, float] = (
            _PotentialTerms(0.0, None, None, None, None),
            0.0,
        )
        self._potential_no_gravity_J = 0.0
        self._totals = EnergyTotals()
        self.contact: ContactForce | None = None
        """A contact task's force term (None: free motion); the subclass applies it."""

    # -- what subclasses provide ------------------------------------------------------------

    @property
    @abstractmethod
    def ds(self) -> DynamicalSystem:
        """The DS this controller follows."""

    @abstractmethod
    def _prepare(self, kin: RobotKinematics, time_s: float) -> float:
        """Evaluate the DS at the current state; return the DS law's potential [J]."""

    @abstractmethod
    def _task_forces(self, kin: RobotKinematics, tank_level_J: float) -> TaskForces:
        """The DS law's forces at the state given to `_prepare`."""

    # -- the tick -----------------------------------------------------------------------------

    @property
    def has_tank(self) -> bool:
        """Whether a tank pays for this controller's non-passive terms."""
        return self._tank_params is not None

    @property
    def routed_posture(self) -> tuple[FloatArray, float] | None:
        """The posture projection the tank paid for over the last period: its torque as
        applied (gated), (n,) [N m], and the share β_s/β_R of its work the tank paid; None when
        no posture spring is routed through the tank."""
        held = self._held
        if not self._routes_posture or held is None or len(held.routed_shares) < 2:
            return None
        return held.components[ROUTED + 1], held.routed_shares[1]

    @property
    def dissipative_torque(self) -> FloatArray | None:
        """The other damping (orientation, nullspace, overspeed) held over the last period, as
        applied, (n,) [N m]; None before the first tick."""
        return None if self._held is None else self._held.components[DISSIPATIVE]

    @property
    def tank_capacity_J(self) -> float | None:
        """s̄ [J], None without a tank."""
        return None if self._tank_params is None else self._tank_params.capacity_J

    def ds_velocity(self, kin: RobotKinematics, time_s: float) -> FloatArray:
        """The task DS's velocity f(x) at the end effector at `time_s` [m/s]."""
        return self.ds.velocity(kin.position)

    @property
    def rate_limit_yields(self) -> int:
        """Ticks on which the torque-rate bound yielded to passivity (see `compute`), over the
        run (the count is handed over on a switch)."""
        return self._totals.rate_limit_yields

    @property
    def torque_bound(self) -> FloatArray:
        """The per-joint bound on |τ| [N·m] this controller keeps its torque within: the
        robot's, or the task's own where it is tighter."""
        return self._torque_bound

    @property
    def rate_bound(self) -> float:
        """The bound on each joint's torque change per period [N·m]."""
        return self._rate_bound

    def energy_state(self) -> EnergyState:
        """The controller's potentials, tank and running totals at the current tick."""
        totals = self._totals
        # tuple.__new__: see `compute`.
        return tuple.__new__(
            EnergyState,
            (
                self._potential_no_gravity_J,
                self._tank_level,
                totals.dissipated_J,
                totals.generated_J,
                totals.deficit_J,
            ),
        )

    def settle(
        self, kin: RobotKinematics, q: FloatArray, gravity_potential_J: float, time_s: float
    ) -> None:
        """Settle the last period's energy at the current state, once per tick: `compute` does
        it too, so a caller that must see the settled tank first (a switch) calls this first."""
        if self._settled_s == time_s:
            return
        self._before_settle(kin, time_s)
        terms = self._potential_terms(kin, q, time_s)
        if self._switch_basis is not None:
            level_J, previous_potential_J = self._switch_basis
            self._switch_basis = None
            self._pay(level_J, terms.potential_J - previous_potential_J)
        # Gravity compensation τ_g = +∂V_g/∂q is the gradient of −V_g: its potential is −V_g.
        potential_with_gravity = terms[0] - gravity_potential_J
        self._settle(q, potential_with_gravity)
        self._potential_no_gravity_J = terms[0]
        self._settled_s = time_s
        self._settled_terms = (terms, potential_with_gravity)

    @abstractmethod
    def _before_settle(self, kin: RobotKinematics, time_s: float) -> None:
        """What a law changes before the tick's potential is taken (a schedule's gains)."""

    def compute(
        self,
        kin: RobotKinematics,
        q: FloatArray,
        dq: FloatArray,
        gravity_potential_J: float,
        time_s: float,
    ) -> Command:
        """One tick: settle the last period's energy, then the torque for the next period.

        Args:
            kin: Kinematics and dynamics at (q, dq).
            q: Joint positions [rad]; dq: joint velocities [rad/s].
            gravity_potential_J: The model's gravity potential at q [J] (g = ∂V_g/∂q).
            time_s: Controller time [s].
        """
        self.settle(kin, q, gravity_potential_J, time_s)
        terms, potential_with_gravity = self._settled_terms
        _potential, posture_error, rotation_error, wall_offset, zone_excess = terms
        forces = self._task_forces(kin, self._tank_level)

        rotation_moment: Vector3 | None = None
        if rotation_error is not None:
            rotation_moment = (-self._rotation_stiffness * (kin.rotation @ rotation_error)).tolist()
        # Every role's wrench through Jᵀ into the ledger's rows, the nullspace terms, the
        # command and its bounds in one call (tick_kernel: compiled, or its numpy reference).
        gravity = kin.gravity_torque
        previous = gravity if self._previous_torque is None else self._previous_torque
        routes_posture = self._routes_posture
        meets_bounds, posture_share, components, command, force = tick_kernel.torque_rows(
            forces,
            wall_offset,
            rotation_moment,
            posture_error,
            zone_excess,
            kin.twist,
            kin.jacobian,
            kin.mass_matrix_inverse,
            gravity,
            dq,
            previous,
            self._posture_gating() if routes_posture else None,
            self._torque_map,
        )
        shares: tuple[float, ...] = (
            (forces.routed_share, posture_share) if routes_posture else (forces.routed_share,)
        )
        # Within the bounds, σ = 1 exactly (see saturation_scale): the usual tick.
        scale = (
            1.0
            if meets_bounds
            else saturation_scale(command, gravity, self._torque_bound, previous, self._rate_bound)
        )
        # No uniform scale meets the rate bound when the command turned faster than the bound
        # lets the torque follow (a gate cutting f_R, say): then each joint is limited instead.
        limited = None if scale is not None else self._limit(command, previous)
        if self._tank_params is not None and (scale is None or scale < 1.0):
            # Both ways of meeting the rate bound cost the tank: a scaled spring does less work
            # than its potential changes by, and per-joint limiting holds on to part of the old
            # torque. When the tank cannot pay the period's predicted cost, passivity outranks
            # smoothness: the rate bound yields for this tick (the torque bound never does).
            charge = self._predicted_limit_charge(components, gravity, command, scale, limited, dq)
            if charge > _LIMIT_CHARGE_SHARE * self._tank_level:
                relaxed = saturation_scale(command, gravity, self._torque_bound, previous, math.inf)
                if relaxed is not None and (scale is None or relaxed > scale):
                    scale, limited = relaxed, None
                    self._totals.rate_limit_yields += 1
        self.last_saturation_scale = 1.0 if scale is None else scale
        if scale is not None and scale < 1.0:
            # Every role scaled alike keeps the sign of its power: damping still dissipates,
            # the gated terms stay gated; gravity compensation stays whole.
            components *= scale
            components[CONSERVATIVE] += (1.0 - scale) * gravity
            applied = np.add.reduce(components, axis=0)
        else:
            applied = command.copy()  # the same sum of the same rows
        clipping: FloatArray | None = None
        if limited is not None:
            # Limited per joint: the difference's work is paid from the tank as an active term.
            clipping = limited - applied
            applied = limited
        # Here and below, tuple.__new__(T, values): the NamedTuple T(*values) at 40 % of the cost of
        # calling T, whose __new__ is a Python function.
        self._held = tuple.__new__(
            HeldTorques, (components, potential_with_gravity, forces.fill_gate, shares, clipping)
        )
        self._previous_q = q.copy()
        self._applied_torque = self._previous_torque  # for a hold, should `applied` be NaN
        self._previous_torque = applied
        return tuple.__new__(Command, (applied, force, scale is None or scale < 1.0, command))

    def _predicted_limit_charge(
        self,
        components: FloatArray,
        gravity: FloatArray,
        command: FloatArray,
        scale: float | None,
        limited: FloatArray | None,
        dq: FloatArray,
    ) -> float:
        """What meeting the limits by `scale` (or per joint, `limited`) is predicted to take
        from the tank over the coming period [J], at the current joint velocity."""
        share = 1.0 if scale is None else scale
        spring = components[CONSERVATIVE] - gravity
        charge = max(-(1.0 - share) * float(spring @ dq), 0.0)
        if limited is not None:
            charge += abs(float((limited - command) @ dq))
        return charge * self._period_s

    def hold_torque(self, kin: RobotKinematics, damping_torque: FloatArray) -> FloatArray:
        """The safe hold's torque, g(q) − `damping_torque` [N·m], within this controller's
        torque and torque-rate limits (its rate state kept current, for a resume)."""
        gravity = kin.gravity_torque
        command = gravity - damping_torque
        previous = self._previous_torque
        if previous is not None and not math.isfinite(previous.dot(previous)):
            # The law failed with a non-finite torque, which the loop never applied: the hold
            # is rate-limited from the torque before it, not from a NaN it could never leave.
            previous = self._applied_torque
        if previous is None:
            previous = gravity
        scale = saturation_scale(command, gravity, self._torque_bound, previous, self._rate_bound)
        if scale is None:
            torque = self._limit(command, previous)
        else:
            torque = gravity + scale * (command - gravity)
        self._previous_torque = torque
        return torque

    def first_period_charge_J(self, kin: RobotKinematics) -> float:
        """What this controller's first period after a switch may take from the tank beyond its
        potential, for the switch's margin [J] (call after `potential_at`)."""
        return 0.0

    def potential_at(self, kin: RobotKinematics, q: FloatArray, time_s: float) -> float:
        """The controller potential [J] (gravity excluded) this controller would have at (q, kin):
        what taking over at this state would add to the storage."""
        self._offered_potential_J = self._potential_terms(kin, q, time_s).potential_J
        return self._offered_potential_J

    def take_over_from(self, previous: TaskSpaceController, cost_J: float) -> None:
        """Continue `previous` after its tick was settled: its totals, its tank less `cost_J`
        (what this controller's potential adds to the storage here, P_new − P_old [J]), and its
        torque-rate state.

        A refund (cost < 0) fills the tank up to s̄ − δ only, the band α keeps free; the rest is
        dissipated, as is what exceeds this controller's capacity (a tankless controller drops
        the whole tank, and reports what it could not pay as generated).
        """
        self._carry_totals(previous)
        self._held = None  # `previous` settled its last period itself
        self._previous_q = None
        self._defer_payment(previous._tank_level, cost_J)

    def resume_from(self, previous: TaskSpaceController, paid_J: float) -> None:
        """Start after a hold: `previous`'s totals, its tank less `paid_J` (the storage this
        controller's potential adds at the resume pose [J]) and its torque-rate state (which
        the hold's torques kept current)."""
        self._carry_totals(previous)
        self._defer_payment(previous._tank_level, paid_J)

    def _carry_totals(self, previous: TaskSpaceController) -> None:
        # The running totals are handed over, not copied: one object books the whole run,
        # whichever controller holds it.
        self._totals = previous._totals
        self._previous_torque = previous._previous_torque

    def continue_motion_of(self, previous: TaskSpaceController) -> None:
        """For a change that keeps the DS and the orientation (a gain change, a resume): keep
        `previous`'s spring targets, where this controller's springs are alike, so that a pose a
        person pushed the arm into does not become the new target. Call before `potential_at`:
        the targets are part of the potential."""
        if previous._orientation == self._orientation:
            self._target_rotation = previous._target_rotation
        if previous._posture == self._posture:
            self._posture_target = previous._posture_target
        if self.contact is not None and previous.contact is not None:
            self.contact.continue_from(previous.contact)

    def sense_wrench(self, wrench: FloatArray | None) -> None:
        """The environment's wrench on the end effector as the robot measured it this tick
        (world [N, N·m]; None where it cannot tell), before `compute`: what a contact task's
        force correction and log read."""
        if self.contact is not None:
            self.contact.sense(wrench)

    def _defer_payment(self, level_J: float, cost_J: float) -> None:
        """Take over a tank at `level_J` whose switch costs `cost_J` at the potential offered
        (`potential_at`); the first settle pays it, with the gains of that tick. Until then
        the tank reads as paid, for what the first gain step may afford."""
        self._switch_basis = (level_J, self._offered_potential_J - cost_J)
        if self._tank_params is None:
            self._tank_level = 0.0
        else:
            paid = level_J - max(cost_J, 0.0)
            self._tank_level = min(max(paid, 0.0), self._switch_ceiling_J)

    def _pay(self, level_J: float, cost_J: float) -> None:
        """Take over a tank at `level_J` less `cost_J` [J] (negative: a refund)."""
        if self._tank_params is None:
            self._totals.dissipated_J += max(level_J - max(cost_J, 0.0), 0.0)
            self._totals.generated_J += max(cost_J - level_J, 0.0)
            self._tank_level = 0.0
            return
        capacity, band = self._tank_params.capacity_J, self._tank_params.band_J
        level = level_J - cost_J
        if cost_J < 0.0:
            # A refund stops at s̄ − δ (or where the tank already was, if above).
            ceiling = max(min(level_J, capacity), capacity - band)
            kept = min(level, ceiling)
            self._totals.dissipated_J += level - kept
            level = kept
        if level < 0.0:
            self._totals.deficit_J += -level
            level = 0.0
        ceiling = self._switch_ceiling_J
        if level > ceiling:
            self._totals.dissipated_J += level - ceiling
            level = ceiling
        self._tank_level = level

    @property
    def _switch_ceiling_J(self) -> float:
        """The most a switch leaves in this controller's tank [J]: its capacity, or s̄ − δ for
        a contact task, whose force a tank in its top band would mute at rest (Table I's
        β_R(0, s̄) = 0; what is above is dissipated, as a refund's is)."""
        params = self._tank_params
        if params is None:
            return 0.0
        if self.contact is not None:
            return params.capacity_J - params.band_J
        return params.capacity_J

    # -- pieces -------------------------------------------------------------------------------

    def _potential_terms(
        self, kin: RobotKinematics, q: FloatArray, time_s: float
    ) -> _PotentialTerms:
        """The potential at the current state and each spring's error (None for springs that
        are off, or a joint-limit zone no joint is in)."""
        if self._posture_target is None:
            self._posture_target = q.copy()
        if self._target_rotation is None:
            self._target_rotation = kin.rotation.copy()
        potential = self._prepare(kin, time_s)
        posture_error: FloatArray | None = None
        if self._posture_stiffness > 0.0:
            posture_error = q - self._posture_target
            potential += 0.5 * self._posture_stiffness * float(posture_error @ posture_error)
        rotation_error: FloatArray | None = None
        if self._rotation_stiffness > 0.0:
            rotation_error = _log_rotation(self._target_rotation.T @ kin.rotation)
            potential += 0.5 * self._rotation_stiffness * float(rotation_error @ rotation_error)
        wall_offset: Vector3 | None = None
        if self._box is not None:
            wall_offset = _offset_from_box(kin.position, *self._box)
            potential += 0.5 * self._wall_stiffness * float(np.dot(wall_offset, wall_offset))
        zone_excess: FloatArray | None = None
        if self._uses_zone and tick_kernel.outside_range(q, self._zone_low, self._zone_high):
            zone_excess = joint_limit_zone_excess(q, self._zone_low, self._zone_high)
            potential += 0.5 * self._zone_stiffness * float(zone_excess @ zone_excess)
        # tuple.__new__: see `compute`.
        return tuple.__new__(
            _PotentialTerms, (potential, posture_error, rotation_error, wall_offset, zone_excess)
        )

    def _settle(self, q: FloatArray, potential_after_J: float) -> None:
        if self._held is None or self._previous_q is None:
            return
        held = self._held
        tank_change, dissipated, generated = tick_kernel.settle_period(
            held.components,
            q,
            self._previous_q,
            held.potential_J,
            potential_after_J,
            held.fill_gate,
            held.routed_shares,
            held.clipping,
            self._tank_params is not None,
        )
        self._totals.dissipated_J += dissipated
        self._totals.generated_J += generated
        if self._tank_params is not None:
            step = update_level(self._tank_level, tank_change, self._tank_params)
            self._tank_level = step.level_J
            self._totals.dissipated_J += step.overflow_J
            self._totals.deficit_J += step.deficit_J

    def _posture_gating(self) -> tick_kernel.PostureGating:
        """What gates the routed posture projection this tick: the tank as it is, and the width
        of the switch in the projection's power [W], which takes the role of λ_1 z."""
        params = self._tank_params
        if params is None:
            raise RuntimeError("a posture projection is routed only through a tank")
        return (
            self._tank_level,
            params.capacity_J,
            params.band_J,
            FULL_SIDE_BAND_RATIO,
            _POSTURE_BAND_PER_NM2,
            _POSTURE_BAND_FLOOR_W,
        )

    def _limit(self, command: FloatArray, previous: FloatArray) -> FloatArray:
        """`command` clipped per joint to the torque bound and within the rate bound of
        `previous` (the fallback when no uniform scale fits)."""
        limited = np.minimum(np.maximum(command, self._negative_torque_bound), self._torque_bound)
        rate = self._rate_bound
        return np.minimum(np.maximum(limited, previous - rate), previous + rate)
