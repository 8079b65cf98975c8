"""The paper's controller B: the DS integrated open loop into a reference, tracked by impedance.

    ẋ_d = f(x_d), x_d(0) = x(0);   F = −D(ẋ − ẋ_d) − K(x − x_d),   K = k I₃, D = d I₃.

Its natural storage ½q̇ᵀMq̇ + ½(x − x_d)ᵀK(x − x_d) is conserved only for a fixed reference:
while x_d moves, the spring and the feed-forward Dẋ_d generate energy, which the energy audit
reports (classic impedance control is passive only in regulation).

In a contact task (`ds_contact`) the reference follows the DS carried onto the surface, the
task's normal force is fed forward, F += γ(d)(F_d + F_i)(−n), and the spring's normal part
fades as the force comes in, K(e − γ(d)(nᵀe)n): hybrid force/motion control, position in free
space and force along the normal in contact, the classical way to press while moving. Its
storage ½K(‖e‖² − γ(nᵀe)²) is a potential only where γ is constant; nothing bounds the force's
work.
"""

from __future__ import annotations

import numpy as np

from pds.protocol.task import BaselineImpedanceSpec, LimitsSpec, OrientationSpec, PostureSpec
from pds.server.control.controller_terms import TaskForces
from pds.server.control.curves import rk4_step
from pds.server.control.ds_contact import ContactForce, activation
from pds.server.control.dynamical_system import DynamicalSystem, FloatArray
from pds.server.control.robot_model import JointLimits, RobotKinematics
from pds.server.control.task_space import TaskSpaceController


class BaselineImpedanceController(TaskSpaceController):
    """Open-loop DS reference + Cartesian impedance (no tank, no inertia shaping)."""

    def __init__(
        self,
        ds: DynamicalSystem,
        spec: BaselineImpedanceSpec,
        orientation: OrientationSpec,
        posture: PostureSpec,
        limits: LimitsSpec,
        joint_limits: JointLimits,
        period_s: float,
        contact: ContactForce | None = None,
    ) -> None:
        super().__init__(orientation, posture, limits, joint_limits, period_s, tank=None)
        self.contact = contact
        self._ds = ds
        self._stiffness = spec.stiffness_N_per_m
        self._damping = spec.damping_Ns_per_m
        self._reference: FloatArray | None = None
        self._reference_velocity = np.zeros(3)
        self._reference_time_s: float | None = None

    @property
    def ds(self) -> DynamicalSystem:
        """The DS whose integral curve is the reference."""
        return self._ds

    @property
    def reference(self) -> FloatArray | None:
        """The current reference x_d [m] (None before the first tick)."""
        return None if self._reference is None else self._reference.copy()

    def _before_settle(self, kin: RobotKinematics, time_s: float) -> None:
        """Nothing: the reference moves in `_prepare`."""

    def _prepare(self, kin: RobotKinematics, time_s: float) -> float:
        if self._reference is None or self._reference_time_s is None:
            self._reference = kin.position.copy()
            self._reference_time_s = time_s
        else:
            # Classical RK4 over the elapsed time: the reference follows the DS integral curve.
            elapsed = time_s - self._reference_time_s
            if elapsed > 0.0:
                self._reference = rk4_step(self._ds, self._reference, elapsed)
                self._reference_time_s = time_s
        self._reference_velocity = self._ds.velocity(self._reference)
        error = kin.position - self._reference
        stored = float(error @ error)
        contact = self.contact
        if contact is not None:
            gamma = activation(
                contact.surface.distance(kin.position), contact.activation_distance_m
            )
            along = float(contact.surface.normal @ error)
            stored -= gamma * along * along
        return 0.5 * self._stiffness * stored

    def _task_forces(self, kin: RobotKinematics, tank_level_J: float) -> TaskForces:
        if self._reference is None:
            raise RuntimeError("_task_forces called before _prepare")
        # On Python floats, as the base class's wrenches (see controller_terms.Vector3).
        k, d = self._stiffness, self._damping
        zero = (0.0, 0.0, 0.0)
        feed_forward = [d * v for v in self._reference_velocity.tolist()]
        error = kin.position - self._reference
        contact = self.contact
        if contact is not None:
            # Hybrid force/motion control: the force fed forward with no tank behind it, and the
            # spring's normal part handed over to it as it comes in.
            force = contact.force(kin.position).tolist()
            feed_forward = [a + b for a, b in zip(feed_forward, force, strict=True)]
            normal = contact.surface.normal
            error = error - (contact.activation * float(normal @ error)) * normal
        return TaskForces(
            conservative=[-k * e for e in error.tolist()],
            tank_damping=zero,
            fill_gate=0.0,
            routed=zero,
            routed_share=1.0,
            dissipative=[-d * v for v in kin.linear_velocity.tolist()],
            active=feed_forward,
        )
