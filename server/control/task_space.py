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
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from pds.protocol.task import LimitsSpec, OrientationSpec, PostureSpec
from pds.server.control.dynamical_system import DynamicalSystem
from pds.server.control.energy_ledger import HeldTorques, PeriodEnergy, settle_period
from pds.server.control.robot_model import RobotKinematics
from pds.server.control.tank import TankParameters, flow_gates, update_level

FloatArray = NDArray[np.float64]

# Regularisation of the task-space inertia inverse near singular configurations [1/kg].
_TASK_INERTIA_REGULARISATION = 1e-6
# Columns of the per-role wrench matrix mapped to torques in one product.
_CONSERVATIVE, _TANK_DAMPING, _ROUTED, _DISSIPATIVE, _ACTIVE = range(5)

# Width of the smooth switch of the posture port's gates in its power P = τᵀq̇ [W], per (N·m)²
# of the projection torque τ: proportional to ‖τ‖², like the DS port, so that the switch is
# never a high-gain loop through the joint velocity; and its floor [W].
_POSTURE_BAND_PER_NM2 = 0.05
_POSTURE_BAND_FLOOR_W = 1e-6


class TaskForces(NamedTuple):
    """A DS law's end-effector forces for one tick, split by energetic role, all (3,) [N].

    Attributes:
        conservative: −∇(potential) part (the potential is what `_prepare` returned).
        tank_damping: Damping whose dissipation feeds the tank (zero without a tank).
        fill_gate: α for that damping.
        routed: Non-conservative part paid from the tank.
        routed_share: β_s/β_R for it.
        dissipative: Other damping.
        active: Parts with no passivity guarantee.
    """

    conservative: FloatArray
    tank_damping: FloatArray
    fill_gate: float
    routed: FloatArray
    routed_share: float
    dissipative: FloatArray
    active: FloatArray


class Command(NamedTuple):
    """What a controller sends for one period.

    Attributes:
        torque: Joint torque to apply, (n,) [N·m], within the limits.
        force: Commanded end-effector force (DS law + safety terms), (3,) [N].
        clipped: Whether a torque or torque-rate limit changed the command.
    """

    torque: FloatArray
    force: FloatArray
    clipped: bool


class EnergyState(NamedTuple):
    """The controller's side of the energy audit at the current tick [J].

    Attributes:
        potential_J: Controller potential (DS λ_1 V_C or baseline spring, posture, orientation,
            walls), gravity excluded.
        tank_J: Tank level s (0 for tankless controllers).
        dissipated_J: Energy dissipated so far.
        generated_J: Energy generated so far that no tank paid for.
        tank_deficit_J: Energy the tank owed but could not pay so far.
    """

    potential_J: float
    tank_J: float
    dissipated_J: float
    generated_J: float
    tank_deficit_J: float


def _log_rotation(rotation: FloatArray) -> FloatArray:
    return np.asarray(pin.log3(rotation))


def quaternion_wxyz_to_matrix(quaternion: list[float]) -> FloatArray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(quaternion, dtype=float) / np.linalg.norm(quaternion)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class TaskSpaceController(ABC):
    """Base of the end-effector controllers: subclasses give the DS law, this does the rest.

    Args:
        orientation: Rotational damping / spring.
        posture: Nullspace posture; its target defaults to the first configuration seen.
        limits: Torque, torque-rate, speed and workspace limits.
        torque_limits: The robot's per-joint torque bounds [N·m] (used unless limits override).
        period_s: Control period [s] (for the torque-rate limit).
        tank: Tank parameters and initial level [J], or None for a tankless controller.
    """

    def __init__(
        self,
        orientation: OrientationSpec,
        posture: PostureSpec,
        limits: LimitsSpec,
        torque_limits: FloatArray,
        period_s: float,
        tank: tuple[TankParameters, float] | None,
    ) -> None:
        self._orientation = orientation
        self._posture = posture
        self._limits = limits
        bounds = limits.joint_torque_Nm if limits.joint_torque_Nm is not None else torque_limits
        self._torque_bound = np.asarray(bounds, dtype=float)
        self._rate_bound = limits.torque_rate_Nm_per_s * period_s
        self._target_rotation: FloatArray | None = (
            quaternion_wxyz_to_matrix(orientation.target_quaternion_wxyz)
            if orientation.target_quaternion_wxyz is not None
            else None
        )
        self._posture_target: FloatArray | None = (
            np.asarray(posture.target_q_rad, dtype=float) if posture.target_q_rad else None
        )
        if self._posture_target is not None and self._posture_target.size != torque_limits.size:
            raise ValueError(
                f"posture.target_q_rad: need {torque_limits.size} joint values, "
                f"got {self._posture_target.size}"
            )
        if self._torque_bound.size != torque_limits.size:
            raise ValueError(
                f"limits.joint_torque_Nm: need {torque_limits.size} values, "
                f"got {self._torque_bound.size}"
            )
        if limits.workspace is not None:
            self._box_low: FloatArray | None = np.asarray(limits.workspace.min_m)
            self._box_high: FloatArray | None = np.asarray(limits.workspace.max_m)
        else:
            self._box_low = self._box_high = None

        self._uses_nullspace = (
            posture.stiffness_Nm_per_rad > 0.0 or posture.damping_Nms_per_rad > 0.0
        )
        self._task_regularisation = _TASK_INERTIA_REGULARISATION * np.eye(6)
        self._wrenches = np.zeros((6, 5))
        self._tank_params = tank[0] if tank is not None else None
        self._tank_level = tank[1] if tank is not None else 0.0
        self._held: HeldTorques | None = None
        self._previous_q: FloatArray | None = None
        self._previous_torque: FloatArray | None = None
        self._potential_no_gravity_J = 0.0
        self._dissipated_J = 0.0
        self._generated_J = 0.0
        self._deficit_J = 0.0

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

    def energy_state(self) -> EnergyState:
        """The controller's potentials, tank and running totals at the current tick."""
        return EnergyState(
            potential_J=self._potential_no_gravity_J,
            tank_J=self._tank_level,
            dissipated_J=self._dissipated_J,
            generated_J=self._generated_J,
            tank_deficit_J=self._deficit_J,
        )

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
        if self._posture_target is None:
            self._posture_target = q.copy()
        if self._target_rotation is None:
            self._target_rotation = kin.rotation.copy()

        ds_potential = self._prepare(kin, time_s)
        posture_error = q - self._posture_target
        k_q = self._posture.stiffness_Nm_per_rad
        rotation_error = _log_rotation(self._target_rotation.T @ kin.rotation)
        k_r = self._orientation.stiffness_Nm_per_rad
        wall_offset = self._wall_offset(kin.position)
        k_w = self._limits.workspace.stiffness_N_per_m if self._limits.workspace else 0.0
        potential = (
            ds_potential
            + 0.5 * k_q * float(posture_error @ posture_error)
            + 0.5 * k_r * float(rotation_error @ rotation_error)
            + 0.5 * k_w * float(wall_offset @ wall_offset)
        )
        # Gravity compensation τ_g = +∂V_g/∂q is the gradient of −V_g: its potential is −V_g.
        self._settle(q, potential - gravity_potential_J)
        self._potential_no_gravity_J = potential

        forces = self._task_forces(kin, self._tank_level)

        # One matrix product maps every role's end-effector wrench to joint torques.
        wrenches = self._wrenches
        force_conservative = forces.conservative - k_w * wall_offset
        wrenches[:3, _CONSERVATIVE] = force_conservative
        wrenches[3:, _CONSERVATIVE] = -k_r * (kin.rotation @ rotation_error)
        wrenches[:3, _TANK_DAMPING] = forces.tank_damping
        wrenches[:3, _ROUTED] = forces.routed
        wrenches[:3, _DISSIPATIVE] = forces.dissipative + self._overspeed_force(kin.linear_velocity)
        wrenches[3:, _DISSIPATIVE] = -self._orientation.damping_Nms_per_rad * kin.angular_velocity
        wrenches[:3, _ACTIVE] = forces.active
        jacobian = kin.jacobian
        torques = jacobian.T @ wrenches
        tau_conservative = kin.gravity_torque + torques[:, _CONSERVATIVE] - k_q * posture_error
        tau_tank_damping = torques[:, _TANK_DAMPING]
        tau_routed = torques[:, _ROUTED]
        tau_dissipative = torques[:, _DISSIPATIVE]
        tau_active = torques[:, _ACTIVE]

        routed: tuple[FloatArray, ...] = (tau_routed,)
        shares: tuple[float, ...] = (forces.routed_share,)
        if self._uses_nullspace:
            # Dynamically consistent nullspace: J̄ᵀ = (J M⁻¹ Jᵀ)⁻¹ J M⁻¹, N = I − Jᵀ J̄ᵀ.
            j_minv = jacobian @ kin.mass_matrix_inverse
            jbar_t = np.linalg.inv(j_minv @ jacobian.T + self._task_regularisation) @ j_minv
            nullspace_velocity = dq - jbar_t.T @ (jacobian @ dq)  # Nᵀ q̇
            damping = self._posture.damping_Nms_per_rad * nullspace_velocity
            tau_dissipative = tau_dissipative - (damping - jacobian.T @ (jbar_t @ damping))
            if k_q > 0.0:
                projection = jacobian.T @ (jbar_t @ (k_q * posture_error))
                if self._tank_params is not None:
                    share, gate = self._posture_gates(
                        float(projection @ dq),
                        _POSTURE_BAND_PER_NM2 * float(projection @ projection)
                        + _POSTURE_BAND_FLOOR_W,
                        self._tank_params,
                    )
                    routed, shares = (tau_routed, gate * projection), (forces.routed_share, share)
                else:
                    tau_active = tau_active + projection

        command = tau_conservative + tau_dissipative + tau_tank_damping + tau_active
        for torque in routed:
            command = command + torque
        applied = self._limit(command)
        clipping = applied - command
        self._held = HeldTorques(
            conservative=tau_conservative,
            potential_J=potential - gravity_potential_J,
            tank_damping=tau_tank_damping,
            fill_gate=forces.fill_gate,
            routed=routed,
            routed_shares=shares,
            dissipative=tau_dissipative,
            active=tau_active,
            clipping=clipping,
        )
        self._previous_q = q.copy()
        self._previous_torque = applied
        force = (
            force_conservative
            + forces.tank_damping
            + forces.routed
            + wrenches[:3, _DISSIPATIVE]
            + forces.active
        )
        return Command(torque=applied, force=force, clipped=bool(clipping.any()))

    # -- pieces -------------------------------------------------------------------------------

    def _settle(self, q: FloatArray, potential_after_J: float) -> None:
        if self._held is None or self._previous_q is None:
            return
        energy: PeriodEnergy = settle_period(
            self._held, q - self._previous_q, potential_after_J, self.has_tank
        )
        self._dissipated_J += energy.dissipated_J
        self._generated_J += energy.generated_J
        if self._tank_params is not None:
            step = update_level(self._tank_level, energy.tank_change_J, self._tank_params)
            self._tank_level = step.level_J
            self._dissipated_J += step.overflow_J
            self._deficit_J += step.deficit_J

    def _posture_gates(
        self, power_W: float, band_W: float, params: TankParameters
    ) -> tuple[float, float]:
        """(β_s/β_R, β_R) for the posture projection, its power [W] in the role of λ_1 z."""
        gates = flow_gates(power_W, self._tank_level, params, z_band=band_W)
        share = gates.beta_s / gates.beta_r if gates.beta_r > 0.0 else 1.0
        return share, gates.beta_r

    def _wall_offset(self, position: FloatArray) -> FloatArray:
        if self._box_low is None or self._box_high is None:
            return np.zeros(3)
        return position - np.clip(position, self._box_low, self._box_high)

    def _overspeed_force(self, velocity: FloatArray) -> FloatArray:
        speed = float(np.sqrt(velocity @ velocity))
        excess = speed - self._limits.max_speed_m_per_s
        if excess <= 0.0:
            return np.zeros(3)
        return -(self._limits.overspeed_damping_Ns_per_m * excess / speed) * velocity

    def _limit(self, command: FloatArray) -> FloatArray:
        bound = self._torque_bound
        limited = np.minimum(np.maximum(command, -bound), bound)
        previous = self._previous_torque
        if previous is not None:
            rate = self._rate_bound
            limited = np.minimum(np.maximum(limited, previous - rate), previous + rate)
        return limited
