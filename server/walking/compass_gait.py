"""The compass-gait biped's hybrid model (Goswami, Thuilot & Espiau 1998; the talk's "Passive
Walking"): the swing phase by Euler–Lagrange, the swing foot's strike as a plastic impact.

Coordinates, q = (θ_1, θ_2): the stance leg's and the swing leg's angles from the upward
vertical, counterclockwise positive, each leg seen from its own foot (the hip is at the stance
foot + l u(θ_1), the swing foot at the hip − l u(θ_2), u(θ) = (−sin θ, cos θ)). The walker goes
toward +x, down a slope of γ (the ground is y = −x tan γ): during a step θ_1 falls from about
−γ + α to −γ − α. Masses: m_H at the hip, m on each leg at a from its foot (b from the hip),
l = a + b.

Swing phase, M(q) q̈ + h(q, q̇) + G(q) = u, with δ = θ_1 − θ_2 and β = m l b:

    M = [[m_H l² + m a² + m l²,  −β cos δ],
         [−β cos δ,              m b²   ]],
    h = (−β sin δ θ̇_2²,  β sin δ θ̇_1²),
    G = ∂V/∂q,  V = g ((m_H l + m a + m l) cos θ_1 − m b cos θ_2)

(V relative to the stance foot). u is the generalised force on the two absolute angles: a
stance-ankle torque and a hip torque together; the passive walker has u = 0.

The guard: the swing foot is on the ground when −2 sin(δ/2) sin(σ + γ) / cos γ = 0, σ the mean
of the two angles: at δ = 0 (the legs pass; the model lets the swing foot through the ground,
as every compass-gait study does) or at θ_1 + θ_2 = −2γ. The strike is the latter with the
swing leg ahead (δ < 0): `guard` is θ_1 + θ_2 + 2γ.

The impact (`impact`): the swing foot sticks, the stance foot leaves the ground without an
impulse, and the legs swap. Angular momentum is conserved about the striking foot for the whole
walker, and about the hip for the old stance leg (the hip's impulse passes through it), which
is Q⁺ q̇⁺ = Q⁻ q̇⁻, the talk's projection q̇⁺ = P_q(q̇⁻). Everything is batched: arrays of states
(…, 4) and of slopes broadcast together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pds.protocol.walkers import CompassGaitProfile

FloatArray = np.ndarray[Any, np.dtype[np.float64]]
BoolArray = np.ndarray[Any, np.dtype[np.bool_]]


@dataclass(frozen=True)
class CompassGait:
    """The walker's constants (the profile's, without its slope)."""

    hip_mass_kg: float
    leg_mass_kg: float
    a_m: float
    b_m: float
    gravity_m_per_s2: float = 9.81

    @classmethod
    def from_profile(cls, profile: CompassGaitProfile) -> CompassGait:
        return cls(
            profile.hip_mass_kg,
            profile.leg_mass_kg,
            profile.a_m,
            profile.b_m,
            profile.gravity_m_per_s2,
        )

    @property
    def leg_length(self) -> float:
        return self.a_m + self.b_m

    @property
    def total_mass_kg(self) -> float:
        return self.hip_mass_kg + 2.0 * self.leg_mass_kg

    # -- the swing phase ------------------------------------------------------------------------

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """M(q), (…, 2, 2)."""
        m, a, b, length = self.leg_mass_kg, self.a_m, self.b_m, self.leg_length
        coupling = -m * length * b * np.cos(q[..., 0] - q[..., 1])
        out = np.empty((*q.shape[:-1], 2, 2))
        out[..., 0, 0] = self.hip_mass_kg * length**2 + m * a**2 + m * length**2
        out[..., 0, 1] = out[..., 1, 0] = coupling
        out[..., 1, 1] = m * b**2
        return out

    def velocity_terms(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        """h(q, q̇): the centripetal terms, (…, 2)."""
        beta_sin = self.leg_mass_kg * self.leg_length * self.b_m * np.sin(q[..., 0] - q[..., 1])
        return np.stack((-beta_sin * dq[..., 1] ** 2, beta_sin * dq[..., 0] ** 2), axis=-1)

    def potential(self, q: FloatArray) -> FloatArray:
        """V(q) relative to the stance foot [J]."""
        m, g = self.leg_mass_kg, self.gravity_m_per_s2
        upright = (self.hip_mass_kg * self.leg_length + m * self.a_m + m * self.leg_length) * g
        result: FloatArray = upright * np.cos(q[..., 0]) - m * self.b_m * g * np.cos(q[..., 1])
        return result

    def gravity(self, q: FloatArray) -> FloatArray:
        """G(q) = ∂V/∂q, (…, 2)."""
        m, g = self.leg_mass_kg, self.gravity_m_per_s2
        upright = (self.hip_mass_kg * self.leg_length + m * self.a_m + m * self.leg_length) * g
        return np.stack(
            (-upright * np.sin(q[..., 0]), m * self.b_m * g * np.sin(q[..., 1])), axis=-1
        )

    def kinetic(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        """½ q̇ᵀ M q̇ [J]."""
        mass = self.mass_matrix(q)
        result: FloatArray = 0.5 * np.einsum("...i,...ij,...j->...", dq, mass, dq)
        return result

    def energy(self, state: FloatArray) -> FloatArray:
        """K + V relative to the stance foot [J]."""
        q, dq = state[..., :2], state[..., 2:]
        result: FloatArray = self.kinetic(q, dq) + self.potential(q)
        return result

    def acceleration(self, state: FloatArray, u: FloatArray | None = None) -> FloatArray:
        """q̈ = M⁻¹ (u − h − G), (…, 2), by the 2 × 2 inverse in closed form."""
        q, dq = state[..., :2], state[..., 2:]
        mass = self.mass_matrix(q)
        rhs = -self.velocity_terms(q, dq) - self.gravity(q)
        if u is not None:
            rhs = rhs + u
        det = mass[..., 0, 0] * mass[..., 1, 1] - mass[..., 0, 1] ** 2
        first = (mass[..., 1, 1] * rhs[..., 0] - mass[..., 0, 1] * rhs[..., 1]) / det
        second = (mass[..., 0, 0] * rhs[..., 1] - mass[..., 0, 1] * rhs[..., 0]) / det
        return np.stack((first, second), axis=-1)

    def derivative(self, state: FloatArray, u: FloatArray | None = None) -> FloatArray:
        """d/dt (q, q̇) = (q̇, q̈): `acceleration`'s arithmetic, fused into the fewest array
        operations, since the integrator spends its time here (four calls an RK4 step)."""
        m, a, b, length, g = (
            self.leg_mass_kg,
            self.a_m,
            self.b_m,
            self.leg_length,
            self.gravity_m_per_s2,
        )
        theta1, theta2, w1, w2 = state[..., 0], state[..., 1], state[..., 2], state[..., 3]
        difference = theta1 - theta2
        cos_d, sin_d = np.cos(difference), np.sin(difference)
        beta = m * length * b
        m11 = self.hip_mass_kg * length**2 + m * a**2 + m * length**2
        m22 = m * b**2
        m12 = -beta * cos_d
        upright = (self.hip_mass_kg * length + m * a + m * length) * g
        rhs1 = beta * sin_d * w2 * w2 + upright * np.sin(theta1)
        rhs2 = -beta * sin_d * w1 * w1 - m * b * g * np.sin(theta2)
        if u is not None:
            rhs1 = rhs1 + u[..., 0]
            rhs2 = rhs2 + u[..., 1]
        det = m11 * m22 - m12 * m12
        out = np.empty_like(state)
        out[..., 0] = w1
        out[..., 1] = w2
        out[..., 2] = (m22 * rhs1 - m12 * rhs2) / det
        out[..., 3] = (m11 * rhs2 - m12 * rhs1) / det
        return out

    # -- the strike -----------------------------------------------------------------------------

    def guard(self, state: FloatArray, slope_rad: FloatArray | float) -> FloatArray:
        """θ_1 + θ_2 + 2γ: zero when the swing foot meets the ground (with δ < 0, ahead)."""
        result: FloatArray = state[..., 0] + state[..., 1] + 2.0 * np.asarray(slope_rad)
        return result

    def impact(self, state: FloatArray) -> FloatArray:
        """The state just after the swing foot strikes at `state`: legs swapped, velocities by
        the two conservation laws (Q⁺ q̇⁺ = Q⁻ q̇⁻)."""
        m, m_h, a, b, length = (
            self.leg_mass_kg,
            self.hip_mass_kg,
            self.a_m,
            self.b_m,
            self.leg_length,
        )
        theta1, theta2 = state[..., 0], state[..., 1]
        cos_d = np.cos(theta1 - theta2)
        # Rows: the whole walker about the striking foot; the old stance leg about the hip.
        pre_11 = (m_h * length**2 + 2.0 * m * a * length) * cos_d - m * a * b
        pre_12 = np.full_like(cos_d, -m * a * b)
        pre_21 = np.full_like(cos_d, -m * a * b)
        momentum = np.stack(
            (
                pre_11 * state[..., 2] + pre_12 * state[..., 3],
                pre_21 * state[..., 2],
            ),
            axis=-1,
        )
        post_11 = m_h * length**2 + m * a**2 + m * (length**2 - length * b * cos_d)
        post_12 = m * (b**2 - length * b * cos_d)
        post_21 = -m * length * b * cos_d
        post_22 = np.full_like(cos_d, m * b**2)
        det = post_11 * post_22 - post_12 * post_21
        new_stance = (post_22 * momentum[..., 0] - post_12 * momentum[..., 1]) / det
        new_swing = (post_11 * momentum[..., 1] - post_21 * momentum[..., 0]) / det
        return np.stack((theta2, theta1, new_stance, new_swing), axis=-1)

    # -- kinematics, for the checks and the figures ---------------------------------------------

    def points(self, state: FloatArray) -> dict[str, FloatArray]:
        """Positions (…, 2) and velocities (…, 2) of the three masses and the swing foot,
        relative to the stance foot."""
        theta1, theta2 = state[..., 0], state[..., 1]
        w1, w2 = state[..., 2], state[..., 3]
        u1 = np.stack((-np.sin(theta1), np.cos(theta1)), axis=-1)
        u2 = np.stack((-np.sin(theta2), np.cos(theta2)), axis=-1)
        du1 = np.stack((-np.cos(theta1), -np.sin(theta1)), axis=-1)
        du2 = np.stack((-np.cos(theta2), -np.sin(theta2)), axis=-1)
        length, a, b = self.leg_length, self.a_m, self.b_m
        w1_, w2_ = w1[..., None], w2[..., None]
        return {
            "hip": length * u1,
            "hip_velocity": length * w1_ * du1,
            "stance_mass": a * u1,
            "stance_mass_velocity": a * w1_ * du1,
            "swing_mass": length * u1 - b * u2,
            "swing_mass_velocity": length * w1_ * du1 - b * w2_ * du2,
            "swing_foot": length * (u1 - u2),
            "swing_foot_velocity": length * w1_ * du1 - length * w2_ * du2,
        }

    def angular_momentum(self, state: FloatArray, about: FloatArray) -> FloatArray:
        """The whole walker's angular momentum about the point `about` (…, 2) [kg·m²/s],
        from its point masses."""
        points = self.points(state)
        total = np.zeros(state.shape[:-1])
        for name, mass in (
            ("hip", self.hip_mass_kg),
            ("stance_mass", self.leg_mass_kg),
            ("swing_mass", self.leg_mass_kg),
        ):
            r = points[name] - about
            v = points[f"{name}_velocity"]
            total = total + mass * (r[..., 0] * v[..., 1] - r[..., 1] * v[..., 0])
        return total
