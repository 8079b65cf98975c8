"""The backend seam: what the controller needs from a simulator or a real robot."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class JointState(NamedTuple):
    """Robot state read at the start of a control tick.

    Attributes:
        time_s: Backend clock [s] (simulation time, or the hardware's clock).
        q: Joint positions, shape (n,) [rad].
        dq: Joint velocities, shape (n,) [rad/s].
        disturbance_torque: Joint torque a disturbance (`DisturbancePort`) exerted over the
            period that ended, held constant in it [N m]; None when the backend applied none or
            cannot tell (hardware: a real push is not metered).
        friction_torque: Joint torque the simulated arm's own friction (viscous and Coulomb)
            exerted over the period that ended, as a mean over the period such that its work is
            `friction_torque · (q − q_previous)` [N m]; None when the arm has no friction or
            the backend cannot tell (hardware: a real arm's friction is not metered).
        contact_work_J: The work the simulated arm's contacts with its surroundings (a rack,
            a table, the floor) did on it over the period that ended [J]; None when nothing
            touched the arm in the period or the backend cannot tell (hardware: a real contact
            is a push the audit does not meter).
        external_wrench: The wrench the surroundings exert on the arm through contact, [f; m]
            in world axes about the end-effector point [N, N·m], as the robot senses it (the
            simulator's contact forces, zero when nothing touches the arm; a driver's
            external-wrench estimate on hardware); None when the robot cannot tell.
    """

    time_s: float
    q: FloatArray
    dq: FloatArray
    disturbance_torque: FloatArray | None = None
    friction_torque: FloatArray | None = None
    contact_work_J: float | None = None
    external_wrench: FloatArray | None = None


class AuditKinematics(NamedTuple):
    """A backend's own kinematics and energies at logged states.

    Attributes:
        jacobians: [J_p; J_r] at the end-effector point, world axes, shape (k, 6, n).
        gravity_torques: g(q) = ∂V_g/∂q, the torque that holds the arm against gravity, (k, n)
            [N m].
        joint_ranges: Each joint's (lower, upper) position limit in the backend's own model,
            (n, 2) [rad].
        kinetic_J: ½ q̇ᵀ M(q) q̇ by the backend's own inertia, (k,) [J] (NaN without q̇).
        gravity_potential_J: The gravity potential by the backend's own model, (k,) [J].
    """

    jacobians: FloatArray
    gravity_torques: FloatArray
    joint_ranges: FloatArray
    kinetic_J: FloatArray
    gravity_potential_J: FloatArray


class Backend(ABC):
    """A robot the controller can drive one control period at a time.

    The controller writes joint torques that are held constant (zero-order hold) for one period.
    Gravity is *not* compensated by the backend: the controller adds it. Virtual forces are the
    controller's to add to the torque it writes (as Jᵀ F, `ControlLoop`): a backend knows
    nothing of them, so a real arm can be one.
    """

    kind: str = "mujoco"
    """Which backend: "mujoco" or "bridge" (`ControllerStatus.backend`)."""
    simulated: bool = True
    """Whether the robot is simulated: a simulated one can be placed (`reset`); a real one
    starts where it is."""
    paces_itself: bool = False
    """Whether `read_state` waits for the robot's next period (a hardware bridge): its caller
    must not pace the loop as well."""

    @property
    @abstractmethod
    def dof(self) -> int:
        """Number of actuated joints."""

    @property
    @abstractmethod
    def model_name(self) -> str:
        """The robot model's name (e.g. "iiwa14")."""

    @property
    @abstractmethod
    def period_s(self) -> float:
        """Control period [s]: the time one `step` advances."""

    @abstractmethod
    def reset(self, q: FloatArray, dq: FloatArray | None = None) -> None:
        """Place the robot at joint positions `q` [rad] with velocities `dq` [rad/s] (default 0)."""

    @abstractmethod
    def read_state(self) -> JointState:
        """Joint state now."""

    @abstractmethod
    def write_torques(self, tau: FloatArray) -> None:
        """Commanded joint torques, shape (n,) [Nm], held for the next period."""

    @abstractmethod
    def step(self) -> None:
        """Advance one control period."""

    def audit_kinematics(
        self, q: FloatArray, dq: FloatArray | None = None
    ) -> AuditKinematics | None:
        """The end-effector Jacobians, the gravity torques and the mechanical energies at each
        row of `q` (k, n) [rad] and `dq` (k, n) [rad/s], by the backend's own model and without
        disturbing its state: what an audit that takes no number from the controller uses,
        after a run. None where the backend cannot tell (hardware)."""
        return None

    def hold_reason(self) -> str | None:
        """Why the controller must hold now (a stale or silent link, a robot that reports a
        fault or holds on its own), or None; asked once a tick, so cheap."""
        return None

    def link_report(self) -> dict[str, object] | None:
        """What the link to the robot did so far (None for a backend without one)."""
        return None

    def link_counters(self) -> dict[str, int]:
        """The link's counters now, cheaply (for the status every few ticks); {} without one."""
        return {}

    def constraint_torque(self) -> FloatArray | None:
        """The joint torque the simulator's joint-limit constraints applied over the last step
        [N m], for metering (not the friction's or the contacts'); None for a backend that
        cannot tell."""
        return None

    def contact_work_J(self) -> float | None:
        """The work the simulated arm's contacts did on it over the last step, as the next
        `read_state` reports it (`JointState.contact_work_J`) [J]; None when nothing touched the
        arm in it or for a backend that cannot tell."""
        return None

    def friction_torque(self) -> FloatArray | None:
        """The joint torque of the simulated arm's friction over the last step, as the next
        `read_state` reports it (`JointState.friction_torque`) [N m]; None without friction or
        for a backend that cannot tell."""
        return None


class DisturbancePort(ABC):
    """A simulator's physical push on the end effector: a disturbance the controller does not
    command, only meters (a simulated human, a scripted perturbation). Simulation only."""

    @abstractmethod
    def apply_disturbance_wrench(self, wrench_world: FloatArray) -> None:
        """Wrench on the end effector, [fx, fy, fz, mx, my, mz] in world axes [N, Nm], acting at
        the end-effector point; held until changed."""

    @abstractmethod
    def disturbance_joint_torque(self) -> FloatArray:
        """Joint torque [Nm] the wrench exerts over the coming period (constant in the period),
        so that its work is exactly `disturbance_joint_torque() @ (q_next - q)`; the next
        `read_state` reports it as `disturbance_torque`."""
