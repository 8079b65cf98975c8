"""Contact tasks in the control core: the motion along a surface, and the force pressed on it.

**The motion** (`ContactDS`). A plane with unit normal n through p, d(x) = nᵀ(x − p) the
distance above it, x_p = x − d n the projection, P_t = I − n nᵀ. The task's DS f_b is evaluated
on the surface and its normal part replaced by a convergence onto the surface:

    f(x) = P_t f_b(x_p) − k_n d n,
    V_C(x) = V_b(x_p) + ½ k_n d²,     f_C = −∇V_C = P_t f_C,b(x_p) − k_n d n,
    f_R = f − f_C = P_t f_R,b(x_p),

exact for any DS whose split is exact: ∂x_p/∂x = P_t, so ∇_x V_b(x_p) = P_t ∇V_b(x_p). The tool
descends onto the surface at the rate k_n while it moves along the DS's flow on it, and the
controller's spring toward the surface is λ_1 k_n [N/m].

**The force** (`ContactForce`). Near the surface a normal force presses into it,

    F_n(x) = γ(d) (F_d + F_i) (−n),     γ(d) = 1 − S(d / a),

S the smooth step, a the activation distance: 0 above a, 1 on and beyond the surface. F_i is an
optional integral correction on the measured normal force. The passive-DS controller applies
it as F_n = λ_1 f_n with f_n = F_n/λ_1 added to f_R, so that its work goes through the tank
with the Table I gates on z = ẋᵀ(f_R + f_n); the baseline adds it as an active feed-forward,
and hands the normal direction from its spring to the force as γ rises (hybrid force/motion
control: `baseline_impedance`).
"""

from __future__ import annotations

import math

import numpy as np

from pds.protocol.contact import ContactSpec
from pds.server.control.dynamical_system import DSValue, DynamicalSystem, FloatArray
from pds.server.control.smooth_step import smooth_step


def activation(distance_m: float, activation_distance_m: float) -> float:
    """γ(d) = 1 − S(d / a): 0 at and beyond `activation_distance_m` above the surface, 1 on and
    beyond it."""
    return 1.0 - smooth_step(distance_m / activation_distance_m)


class PlaneSurface:
    """A plane through `point` [m] with the outward unit normal `normal`."""

    def __init__(self, point: FloatArray, normal: FloatArray) -> None:
        normal = np.asarray(normal, dtype=float)
        self.point = np.asarray(point, dtype=float)
        self.normal = normal / np.linalg.norm(normal)

    def distance(self, x: FloatArray) -> float:
        """d(x) = nᵀ(x − p) [m]: above the surface d > 0, beyond it d < 0."""
        return float(self.normal.dot(x - self.point))


class ContactDS(DynamicalSystem):
    """The DS `base` carried onto `surface`, reached at the rate `approach_rate` k_n [1/s]."""

    def __init__(self, base: DynamicalSystem, surface: PlaneSurface, approach_rate: float) -> None:
        if base.dim != 3:
            raise ValueError(f"ContactDS: expected a 3-D DS, got {base.dim}-D")
        self._base = base
        self._surface = surface
        self._rate = float(approach_rate)
        attractor = base.attractor
        self._attractor = attractor - surface.distance(attractor) * surface.normal

    @property
    def base(self) -> DynamicalSystem:
        """The DS followed on the surface."""
        return self._base

    @property
    def surface(self) -> PlaneSurface:
        return self._surface

    @property
    def dim(self) -> int:
        return 3

    @property
    def attractor(self) -> FloatArray:
        """The base's attractor, projected onto the surface (it lies within 1 mm of it)."""
        return self._attractor.copy()

    def evaluate(self, x: FloatArray) -> DSValue:
        n = self._surface.normal
        d = self._surface.distance(x)
        value = self._base.evaluate(x - d * n)
        approach = (-self._rate * d) * n
        f_c = value.f_c - float(n.dot(value.f_c)) * n + approach
        f_r = value.f_r - float(n.dot(value.f_r)) * n
        return DSValue(f_c + f_r, f_c, f_r, value.potential + 0.5 * self._rate * d * d)

    def distance_to_goal(self, x: FloatArray) -> float:
        """The base's distance on the surface, and the height above it."""
        d = self._surface.distance(x)
        return math.hypot(self._base.distance_to_goal(x - d * self._surface.normal), d)

    def velocity(self, x: FloatArray) -> FloatArray:
        n = self._surface.normal
        d = self._surface.distance(x)
        f = self._base.velocity(x - d * n)
        return f - (float(n.dot(f)) + self._rate * d) * n


class ContactForce:
    """The normal force term of a contact task, with its live setpoint and the integral state.

    Args:
        spec: The task's contact section.
        period_s: The control period [s] (the integral's step).
    """

    def __init__(self, spec: ContactSpec, period_s: float) -> None:
        surface = spec.surface
        self.surface = PlaneSurface(np.asarray(surface.point_m), np.asarray(surface.normal))
        self.force_N = spec.force_N
        self.activation_distance_m = spec.activation_distance_m
        self._integral_gain = spec.force_integral_gain_per_s
        self._integral_limit_ratio = spec.integral_limit_ratio
        self._period_s = period_s
        self.integral_N = 0.0
        self.activation = 0.0
        self.measured_normal_N = math.nan
        """The measured normal force F_n = nᵀ f_env of the last tick [N] (NaN: not measured)."""
        self.last_force: FloatArray = np.zeros(3)
        """The force term of the last tick, before any gate [N]."""

    def continue_from(self, previous: ContactForce) -> None:
        """Keep the integral of a contact task this one changes (a new setpoint, say)."""
        limit = self._integral_limit_ratio * self.force_N
        self.integral_N = min(max(previous.integral_N, -limit), limit)

    def sense(self, wrench: FloatArray | None) -> None:
        """The environment's wrench on the end effector this tick (world [N, N·m]), or None
        where the robot cannot tell."""
        if wrench is None:
            self.measured_normal_N = math.nan
            return
        self.measured_normal_N = float(self.surface.normal.dot(wrench[:3]))

    def force(self, x: FloatArray) -> FloatArray:
        """γ(d)(F_d + F_i)(−n) at the tool's position `x` [N], stepping the integral first."""
        gamma = activation(self.surface.distance(x), self.activation_distance_m)
        self.activation = gamma
        if self._integral_gain > 0.0:
            measured = self.measured_normal_N
            if gamma > 0.0 and math.isfinite(measured):
                limit = self._integral_limit_ratio * self.force_N
                step = self._integral_gain * (self.force_N - measured) * self._period_s
                self.integral_N = min(max(self.integral_N + gamma * step, -limit), limit)
            elif gamma == 0.0:
                self.integral_N = 0.0  # off the surface: no wind-up for the next contact
        magnitude = gamma * (self.force_N + self.integral_N)
        force = (-magnitude) * self.surface.normal
        self.last_force = force
        return force

    @property
    def desired_normal_N(self) -> float:
        """What the term asks of the contact now: γ(d)(F_d + F_i) [N]."""
        return self.activation * (self.force_N + self.integral_N)
