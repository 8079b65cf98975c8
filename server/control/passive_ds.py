"""The passive-DS controller (Kronander & Billard, eq. 8) on the end-effector position:

    F = −D(f) ẋ + λ_1 f_C(x) + β_R(z, s) λ_1 f_R(x),      z = ẋᵀ f_R(x),
    ṡ = α(s) ẋᵀ D ẋ − β_s(z, s) λ_1 z,

with storage W = ½q̇ᵀMq̇ + λ_1 V_C + s (+ the posture and orientation potentials of the base
class), so that Ẇ ≤ ẋᵀF_ext. The tank is updated from the exact work each held torque did over the
period (see energy_ledger), so the inequality holds in discrete time too.
"""

from __future__ import annotations

import numpy as np

from pds.protocol.task import (
    GainPointSpec,
    GainScheduleSpec,
    LimitsSpec,
    OrientationSpec,
    PassiveDSControllerSpec,
    PostureSpec,
)
from pds.server.control import tick_kernel
from pds.server.control.controller_terms import TaskForces, Vector3
from pds.server.control.damping import DampingMatrix
from pds.server.control.ds_contact import ContactForce
from pds.server.control.dynamical_system import DSValue, DynamicalSystem, FloatArray
from pds.server.control.robot_model import JointLimits, RobotKinematics
from pds.server.control.tank import FULL_SIDE_BAND_RATIO, TankGates, TankParameters
from pds.server.control.task_space import TaskSpaceController

# Least tank energy a gain schedule leaves untouched [J].
_SCHEDULE_RESERVE_J = 1e-3
# Share of the tank's level a rise of λ_1 may spend per tick when the tank is below its band.
_CLIMB_SHARE = 1e-3


class _Schedule:
    """A `GainScheduleSpec`, ready to interpolate (np.interp per eigenvalue)."""

    def __init__(self, spec: GainScheduleSpec, dim: int) -> None:
        self._by_distance = spec.variable == "distance"
        self._at = np.array([p.at for p in spec.points])
        self._lambdas = np.array(
            [np.broadcast_to(p.lambdas_Ns_per_m, (dim,)) for p in spec.points], dtype=float
        )

    def variable(self, position: FloatArray, elapsed_s: float, ds: DynamicalSystem) -> float:
        if self._by_distance:
            return float(np.linalg.norm(position - ds.attractor))
        return elapsed_s

    def lambdas_at(self, value: float) -> FloatArray:
        return np.array(
            [np.interp(value, self._at, column) for column in self._lambdas.T], dtype=float
        )


# Smallest width of the β switch in z [m²/s²], where f_R itself vanishes.
_Z_BAND_FLOOR = 1e-8


class PassiveDSController(TaskSpaceController):
    """Controller A of the paper, with gravity, orientation, posture and limits from the base.

    Args:
        ds: The task DS, 3-D end-effector position [m] → velocity [m/s].
        spec: λ_1..λ_N, tank and the (unsafe, demonstration-only) tank bypass.
        orientation, posture, limits, joint_limits, period_s: see TaskSpaceController.
        contact: A contact task's force term: added to f_R as F_n/λ_1, so that the tank pays
            its work through the gates of f_R (without a tank, `bypass_tank`, it is active).
    """

    def __init__(
        self,
        ds: DynamicalSystem,
        spec: PassiveDSControllerSpec,
        orientation: OrientationSpec,
        posture: PostureSpec,
        limits: LimitsSpec,
        joint_limits: JointLimits,
        period_s: float,
        contact: ContactForce | None = None,
    ) -> None:
        tank_params = TankParameters(capacity_J=spec.tank.capacity_J, band_J=spec.tank.band_J)
        self._z_band_relative = spec.tank.z_smoothing_relative
        super().__init__(
            orientation,
            posture,
            limits,
            joint_limits,
            period_s,
            tank=None if spec.bypass_tank else (tank_params, spec.tank.initial_J),
        )
        self._ds = ds
        self._lambdas = spec.lambdas(ds.dim)
        self._lambda_1 = float(self._lambdas[0])
        self._damping = DampingMatrix(self._lambdas, spec.flow_speed_epsilon_m_per_s)
        self._schedule_spec = spec.schedule
        self._schedule = _Schedule(spec.schedule, ds.dim) if spec.schedule is not None else None
        self._activated_s: float | None = None
        self._value: DSValue | None = None
        self.last_gates = TankGates(1.0, 1.0, 1.0)
        self.last_z = 0.0
        self._last_damping_force: Vector3 = (0.0, 0.0, 0.0)
        self.contact = contact

    @property
    def ds(self) -> DynamicalSystem:
        """The DS being followed."""
        return self._ds

    @property
    def lambdas(self) -> FloatArray:
        """λ_1..λ_N in force now [N·s/m] (a schedule moves them)."""
        return self._lambdas.copy()

    @property
    def lambda_1(self) -> float:
        """λ_1 in force now [N·s/m]."""
        return self._lambda_1

    def _before_settle(self, kin: RobotKinematics, time_s: float) -> None:
        if self._activated_s is None:
            self._activated_s = time_s
        if self._schedule is not None:
            self._follow_schedule(kin.position, time_s)

    def continue_motion_of(self, previous: TaskSpaceController) -> None:
        """The spring targets, and for the same DS the damping basis and, if the schedule is
        unchanged, its clock: a gain change or a resume does not restart the motion."""
        super().continue_motion_of(previous)
        if isinstance(previous, PassiveDSController):
            self._damping.carry_basis(previous._damping)
            if self._schedule_spec == previous._schedule_spec:
                self._activated_s = previous._activated_s

    def _follow_schedule(self, position: FloatArray, time_s: float) -> None:
        """Move the gains toward the schedule, λ_1 only as far as the tank can pay.

        Raising λ_1 by Δ raises the storage by Δ·V_C(x), which the next settle pays from the
        tank; so the rise is capped at what the tank holds beyond a small reserve. Lowering λ_1
        releases storage and is always allowed.
        """
        if self._schedule is None or self._activated_s is None:
            return
        value = self._schedule.variable(position, time_s - self._activated_s, self._ds)
        target = self._schedule.lambdas_at(value)
        lambda_1 = target[0]
        rise = lambda_1 - self._lambda_1
        if rise > 0.0 and self._tank_params is not None:
            potential = self._ds.evaluate(position).potential
            # Keep the tank's empty band δ: below it the gates cut f_R, and each period's own
            # small costs still need paying. Yet a tank that holds less than δ (after a resume,
            # say) must not freeze the rise for good: it may spend a small share of its level
            # each tick, which near the attractor, where V_C is small, completes the rise.
            reserve = max(_SCHEDULE_RESERVE_J, self._tank_params.band_J)
            affordable = max(self._tank_level - reserve, _CLIMB_SHARE * self._tank_level)
            if rise * potential > affordable:
                lambda_1 = self._lambda_1 + affordable / potential
        target[0] = lambda_1
        if not np.array_equal(target, self._lambdas):
            self._lambdas = target
            self._lambda_1 = float(lambda_1)
            self._damping.set_lambdas(target)

    def first_period_charge_J(self, kin: RobotKinematics) -> float:
        """β_s λ_1 |ẋᵀf_R| dt at most: what f_R takes from the tank over one period."""
        value = self._value
        if value is None:
            return 0.0
        return self._lambda_1 * abs(float(kin.linear_velocity @ value.f_r)) * self._period_s

    def fit_potential(
        self, kin: RobotKinematics, q: FloatArray, time_s: float, budget_J: float
    ) -> float:
        """Lower λ_1 so that this controller's potential at (q, kin) fits in `budget_J`, and let
        it rise back to the task's λ_1 as the tank can pay, like a schedule's rise.

        What resuming far from the attractor needs: the full potential λ_1 V_C(x) may exceed
        the tank, but moving toward the attractor under a smaller λ_1 releases potential that
        the damping dissipates into the tank, which pays for the next rise. Returns the
        potential [J] at the state after lowering (unchanged if it already fits, or if the
        other springs alone exceed the budget)."""
        total = self.potential_at(kin, q, time_s)
        value = self._value
        if total <= budget_J or value is None or value.potential <= 0.0:
            return total
        others = total - self._lambda_1 * value.potential
        if others >= budget_J or self._tank_params is None:
            return total
        if self._schedule is None:
            # Hold the task's own gains as the target that λ_1 climbs back to.
            point = GainPointSpec(at=0.0, lambdas_Ns_per_m=[float(v) for v in self._lambdas])
            spec = GainScheduleSpec(variable="time", points=[point])
            self._schedule = _Schedule(spec, self._ds.dim)
        lowered = self._lambdas.copy()
        lowered[0] = (budget_J - others) / value.potential
        self._lambdas = lowered
        self._lambda_1 = float(lowered[0])
        self._damping.set_lambdas(lowered)
        return self.potential_at(kin, q, time_s)

    def ds_velocity(self, kin: RobotKinematics, time_s: float) -> FloatArray:
        # The tick's own evaluation when the tick was settled (not in a hold): no second one.
        if self._value is not None and self._settled_s == time_s:
            return self._value.f
        return self.ds.velocity(kin.position)

    def _prepare(self, kin: RobotKinematics, time_s: float) -> float:
        self._value = self._ds.evaluate(kin.position)
        return self._lambda_1 * self._value.potential

    @property
    def last_damping_force(self) -> FloatArray:
        """The DS damping force −D(f) ẋ of the last tick, before the torque limits, (3,) [N]."""
        return np.array(self._last_damping_force)

    @property
    def last_damping_force_components(self) -> Vector3:
        """`last_damping_force` as three floats [N], without building an array (for a log
        written every tick)."""
        return self._last_damping_force

    def _task_forces(self, kin: RobotKinematics, tank_level_J: float) -> TaskForces:
        value = self._value
        if value is None:
            raise RuntimeError("_task_forces called before _prepare")
        velocity = kin.linear_velocity
        closed_form = self._damping.closed_form
        params = self._tank_params
        f, f_r = value.f, value.f_r
        contact = self.contact
        if contact is not None:
            # F_n = λ_1 f_n with f_n in f_R: the tank pays the force's work, gated on
            # z = ẋᵀ(f_R + f_n) (docs/contact.md). The damping's first direction is the motion
            # along the surface, f's tangential part: with λ_1 ≠ λ_2 a direction tilted by the
            # DS's approach term would turn tangential damping into a normal force.
            force = contact.force(kin.position)
            if self._lambda_1 > 0.0:
                f_r = f_r + force / self._lambda_1
            normal = contact.surface.normal
            f = f - float(normal.dot(f)) * normal
        # One call (tick_kernel: compiled, or its Python reference): the damping, z, the
        # tank's gates and the forces by role.
        forces, damping_force, z, alpha, beta_s, beta_r = tick_kernel.passive_ds_forces(
            velocity,
            f,
            value.f_c,
            f_r,
            self._lambda_1,
            closed_form,
            None if closed_form is not None else self._damping.force(f, velocity).tolist(),
            None
            if params is None
            else (
                tank_level_J,
                params.capacity_J,
                params.band_J,
                FULL_SIDE_BAND_RATIO,
                self._z_band_relative,
                _Z_BAND_FLOOR,
            ),
        )
        self._last_damping_force = damping_force
        self.last_z = z
        # tuple.__new__(T, values): the NamedTuple T(*values) at 40 % of the cost of calling T
        # (whose __new__ is a Python function).
        self.last_gates = tuple.__new__(TankGates, (alpha, beta_s, beta_r))
        return tuple.__new__(TaskForces, forces)
