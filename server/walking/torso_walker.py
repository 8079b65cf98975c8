"""The talk's "biped with a torso walking on level ground": the compass gait with a torso, a
point mass m_T at L_T above the hip, held upright by a PD torque at the hip ("A PD-type control
is used to stabilize the torso in the inverted position. The resulting system is analyzed via
the Poincaré map to find a stable limit cycle. The details are omitted.")

The details chosen here, and why:

- **On level ground by controlled symmetry.** The legs alone have no gait on level ground, and
  a torso PD whose reaction acts on the legs does not give them one: with the swing leg passive
  and the reaction on the stance leg, on the swing leg or shared, the walker fell forward
  within its first step in every one of 24 settings tried (leans 0.05–0.3 rad forward, gains
  100–300 N·m/rad, a 5 or 10 kg torso). So the walker takes the symmetry law of the talk's
  previous slide, u_A = G(q) − G(q + Δ(1, 1, 1)) with Δ = −3°: it walks on level ground as on
  the 3° slope, and the torso's potential is shifted with the legs'.
- **The PD** holds the torso at `lean_rad` from the vertical, with its reaction on the stance
  leg: τ = K_p (θ_ref − θ_3) − K_d θ̇_3 on the torso, −τ on the stance leg. `lean_rad` = +3°:
  upright in the frame of the 3° slope the law maps to.

Coordinates q = (θ_1, θ_2, θ_3): the compass gait's two leg angles (`compass_gait`'s
conventions) and the torso's angle from the upward vertical, counterclockwise positive (the
torso's mass is at the hip + L_T (−sin θ_3, cos θ_3)). The torso adds to the compass gait's
M, h and G (c = m_T l L_T):

    M_11 += m_T l²,  M_33 = m_T L_T²,  M_13 = c cos(θ_1 − θ_3),
    h_1 += c sin(θ_1 − θ_3) θ̇_3²,  h_3 = −c sin(θ_1 − θ_3) θ̇_1²,
    V += m_T g (l cos θ_1 + L_T cos θ_3).

The strike is the compass gait's, with the torso's angle unchanged; three angular momenta are
conserved (the hip's torque is finite, so it deals no impulse): the whole walker's about the
striking foot, the leaving leg's about the hip, and the torso's about the hip. They are linear
in the velocities, so the impact solves A(q⁺) q̇⁺ = A⁻(q⁻) q̇⁻, with each A built column by
column from the point masses' momenta at unit velocities: no hand-derived impact matrix (with
a negligible torso it gives the compass gait's impact, tested).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pds.server.walking.compass_gait import CompassGait, FloatArray


@dataclass(frozen=True)
class TorsoWalker:
    """The compass gait `legs` with a torso and its PD."""

    legs: CompassGait
    torso_mass_kg: float
    torso_length_m: float
    lean_rad: float
    """θ_ref: the torso's set angle (negative: leaning forward)."""
    kp_Nm_per_rad: float
    kd_Nms_per_rad: float
    symmetry_shift_rad: float = 0.0
    """Δ of the controlled-symmetry law u_A = G(q) − G(q + Δ(1, 1, 1)) (0: none)."""

    # -- the swing phase ------------------------------------------------------------------------

    def derivative(self, state: FloatArray) -> FloatArray:
        """d/dt (q, q̇) for states (…, 6), the PD's torque included."""
        legs, m_t, big_l = self.legs, self.torso_mass_kg, self.torso_length_m
        m, a, b, g = legs.leg_mass_kg, legs.a_m, legs.b_m, legs.gravity_m_per_s2
        length = legs.leg_length
        t1, t2, t3 = state[..., 0], state[..., 1], state[..., 2]
        w1, w2, w3 = state[..., 3], state[..., 4], state[..., 5]
        d12, d13 = t1 - t2, t1 - t3
        beta, c = m * length * b, m_t * length * big_l
        mass = np.zeros((*state.shape[:-1], 3, 3))
        mass[..., 0, 0] = legs.hip_mass_kg * length**2 + m * a**2 + m * length**2 + m_t * length**2
        mass[..., 1, 1] = m * b**2
        mass[..., 2, 2] = m_t * big_l**2
        mass[..., 0, 1] = mass[..., 1, 0] = -beta * np.cos(d12)
        mass[..., 0, 2] = mass[..., 2, 0] = c * np.cos(d13)
        h = np.stack(
            (
                -beta * np.sin(d12) * w2**2 + c * np.sin(d13) * w3**2,
                beta * np.sin(d12) * w1**2,
                -c * np.sin(d13) * w1**2,
            ),
            axis=-1,
        )
        upright = (legs.hip_mass_kg * length + m * a + m * length + m_t * length) * g
        gravity = np.stack(
            (-upright * np.sin(t1), m * b * g * np.sin(t2), -m_t * big_l * g * np.sin(t3)),
            axis=-1,
        )
        torque = self.kp_Nm_per_rad * (self.lean_rad - t3) - self.kd_Nms_per_rad * w3
        u = np.stack((-torque, np.zeros_like(torque), torque), axis=-1)
        if self.symmetry_shift_rad:
            shifted = state[..., :3] + self.symmetry_shift_rad
            s1, s2, s3 = shifted[..., 0], shifted[..., 1], shifted[..., 2]
            virtual = np.stack(
                (-upright * np.sin(s1), m * b * g * np.sin(s2), -m_t * big_l * g * np.sin(s3)),
                axis=-1,
            )
            u = u + gravity - virtual
        acceleration = np.linalg.solve(mass, (u - h - gravity)[..., None])[..., 0]
        return np.concatenate((state[..., 3:], acceleration), axis=-1)

    def energy(self, state: FloatArray) -> FloatArray:
        """K + V relative to the stance foot [J]."""
        points = self._points(state[..., :3], state[..., 3:])
        g = self.legs.gravity_m_per_s2
        total = np.zeros(state.shape[:-1])
        for name, mass in self._masses():
            position, velocity = points[name]
            total = total + mass * (0.5 * (velocity**2).sum(axis=-1) + g * position[..., 1])
        result: FloatArray = total
        return result

    # -- the strike -----------------------------------------------------------------------------

    def guard(self, state: FloatArray, slope_rad: FloatArray | float) -> FloatArray:
        result: FloatArray = state[..., 0] + state[..., 1] + 2.0 * np.asarray(slope_rad)
        return result

    def impact(self, state: FloatArray) -> FloatArray:
        """Just after the strike at `state` (…, 6): legs swapped, the torso's angle kept, the
        velocities from the three conserved momenta."""
        flat = np.atleast_2d(state)
        out = np.empty_like(flat)
        for k, row in enumerate(flat):
            q_pre = row[:3]
            q_post = np.array([q_pre[1], q_pre[0], q_pre[2]])
            foot = self._points(q_pre, np.zeros(3))["swing_foot"][0]
            before = self._momenta(q_pre, row[3:], foot, leaving="stance")
            matrix = np.column_stack(
                [self._momenta(q_post, unit, np.zeros(2), leaving="swing") for unit in np.eye(3)]
            )
            out[k, :3] = q_post
            out[k, 3:] = np.linalg.solve(matrix, before)
        result: FloatArray = out.reshape(state.shape)
        return result

    def _masses(self) -> tuple[tuple[str, float], ...]:
        legs = self.legs
        return (
            ("hip", legs.hip_mass_kg),
            ("stance_mass", legs.leg_mass_kg),
            ("swing_mass", legs.leg_mass_kg),
            ("torso", self.torso_mass_kg),
        )

    def _points(self, q: FloatArray, dq: FloatArray) -> dict[str, tuple[FloatArray, FloatArray]]:
        legs = self.legs
        length, a, b, big_l = legs.leg_length, legs.a_m, legs.b_m, self.torso_length_m

        def unit(theta: FloatArray) -> FloatArray:
            return np.stack((-np.sin(theta), np.cos(theta)), axis=-1)

        def rate(theta: FloatArray, w: FloatArray) -> FloatArray:
            return np.stack((-np.cos(theta), -np.sin(theta)), axis=-1) * np.asarray(w)[..., None]

        u1, u2, u3 = unit(q[..., 0]), unit(q[..., 1]), unit(q[..., 2])
        r1, r2, r3 = (
            rate(q[..., 0], dq[..., 0]),
            rate(q[..., 1], dq[..., 1]),
            rate(q[..., 2], dq[..., 2]),
        )
        return {
            "hip": (length * u1, length * r1),
            "stance_mass": (a * u1, a * r1),
            "swing_mass": (length * u1 - b * u2, length * r1 - b * r2),
            "torso": (length * u1 + big_l * u3, length * r1 + big_l * r3),
            "swing_foot": (length * (u1 - u2), length * (r1 - r2)),
        }

    def _momenta(
        self, q: FloatArray, dq: FloatArray, about: FloatArray, leaving: str
    ) -> FloatArray:
        """(the whole walker's angular momentum about `about`, the leaving leg's about the hip,
        the torso's about the hip); the leaving leg is the stance leg before a strike and the
        swing leg after it."""
        points = self._points(q, dq)

        def moment(position: FloatArray, velocity: FloatArray, origin: FloatArray) -> float:
            r = position - origin
            return float(r[0] * velocity[1] - r[1] * velocity[0])

        whole = sum(mass * moment(*points[name], about) for name, mass in self._masses())
        hip = points["hip"][0]
        leg = self.legs.leg_mass_kg * moment(*points[f"{leaving}_mass"], hip)
        torso = self.torso_mass_kg * moment(*points["torso"], hip)
        return np.array([whole, leg, torso])


def rk4_step(walker: TorsoWalker, state: FloatArray, h: float) -> FloatArray:
    k1 = walker.derivative(state)
    k2 = walker.derivative(state + 0.5 * h * k1)
    k3 = walker.derivative(state + 0.5 * h * k2)
    k4 = walker.derivative(state + h * k3)
    result: FloatArray = state + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return result


STEP_S = 1e-3
GUARD_TOLERANCE = 1e-12
MAX_STEP_S = 3.0


def take_step(
    walker: TorsoWalker, start: FloatArray, slope_rad: float = 0.0
) -> tuple[FloatArray | None, float, list[FloatArray]]:
    """One step from just after a strike: the state just after the next one (None: the walker
    fell or took too long), the step's time, and the states on the way."""
    state = np.asarray(start, dtype=float)
    path = [state]
    elapsed = 0.0
    while elapsed < MAX_STEP_S:
        nxt = rk4_step(walker, state, STEP_S)
        if walker.legs.leg_length * np.cos(nxt[0]) < 0.3 * walker.legs.leg_length:
            return None, elapsed, path
        armed = state[0] < state[1] and nxt[0] < nxt[1]
        g_now, g_next = walker.guard(state, slope_rad), walker.guard(nxt, slope_rad)
        if armed and (g_now > 0.0) != (g_next > 0.0):
            located, dt = _locate(walker, state, slope_rad, lambda x: walker.guard(x, slope_rad))
            path.append(located)
            return walker.impact(located), elapsed + dt, path
        state = nxt
        path.append(state)
        elapsed += STEP_S
    return None, elapsed, path


def _locate(
    walker: TorsoWalker,
    state: FloatArray,
    slope_rad: float,
    guard: Callable[[FloatArray], FloatArray],
) -> tuple[FloatArray, float]:
    low, high = 0.0, STEP_S
    g_low = float(guard(state))
    best = state
    for _ in range(60):
        middle = 0.5 * (low + high)
        trial = rk4_step(walker, state, middle)
        g_mid = float(guard(trial))
        if (g_mid > 0.0) == (g_low > 0.0):
            low, g_low = middle, g_mid
        else:
            high = middle
        best = trial
        if abs(g_mid) < GUARD_TOLERANCE:
            break
    return best, 0.5 * (low + high)


TORSO_MASS_KG = 10.0
TORSO_LENGTH_M = 0.4
TORSO_KP_NM_PER_RAD = 400.0
"""The study's torso, chosen (the talk gives no figures): as heavy as the hip, 0.4 m above it,
its PD critically damped on its inertia about the hip, K_d = 2 √(K_p m_T L_T²)."""


def level_walker(legs: CompassGait, passive_slope_rad: float) -> TorsoWalker:
    """The study's walker: the torso above, upright in the passive slope's frame, walking on
    level ground by the symmetry law from `passive_slope_rad`."""
    kd = 2.0 * np.sqrt(TORSO_KP_NM_PER_RAD * TORSO_MASS_KG * TORSO_LENGTH_M**2)
    return TorsoWalker(
        legs,
        TORSO_MASS_KG,
        TORSO_LENGTH_M,
        passive_slope_rad,
        TORSO_KP_NM_PER_RAD,
        float(kd),
        -passive_slope_rad,
    )


def full_state(z: FloatArray, slope_rad: float = 0.0) -> FloatArray:
    """(θ_1, θ_2, θ_3, θ̇_1, θ̇_2, θ̇_3) on the section from z = (θ_1, θ_3, θ̇_1, θ̇_2, θ̇_3)."""
    return np.array([z[0], -2.0 * slope_rad - z[0], z[1], z[2], z[3], z[4]])


def reduced(state: FloatArray) -> FloatArray:
    result: FloatArray = state[[0, 2, 3, 4, 5]]
    return result


@dataclass(frozen=True)
class TorsoGait:
    z: FloatArray
    residual: float
    period_s: float
    multipliers: np.ndarray[Any, Any]

    @property
    def stable(self) -> bool:
        return bool(np.max(np.abs(self.multipliers)) < 1.0)


SETTLE_STEPS = 100


def step_map(walker: TorsoWalker, z: FloatArray) -> tuple[FloatArray | None, float]:
    after, duration, _ = take_step(walker, full_state(z))
    return (None if after is None else reduced(after)), duration


def find_torso_gait(walker: TorsoWalker, guess: FloatArray, tolerance: float = 1e-10) -> TorsoGait:
    """The fixed point of the 5-D step map, and its multipliers: first walked from `guess`
    until a step changes the state by less than 1e-6 (at most 100 steps: Newton's method on
    this map wanders off from a start as far as the compass gait's), then Newton's method.

    Raises:
        RuntimeError: The walker fell, or Newton did not converge in 30 steps.
    """
    z = np.asarray(guess, dtype=float).copy()
    for _ in range(SETTLE_STEPS):
        image, _ = step_map(walker, z)
        if image is None:
            raise RuntimeError(f"the torso walker fell from {z.tolist()}")
        moved = float(np.linalg.norm(image - z))
        z = image
        if moved < 1e-6:
            break
    step = 1e-6
    for _ in range(30):
        image, duration = step_map(walker, z)
        if image is None:
            raise RuntimeError(f"the torso walker fell from {z.tolist()}")
        error = image - z
        jac = np.empty((5, 5))
        for i in range(5):
            offset = np.zeros(5)
            offset[i] = step
            plus, _ = step_map(walker, z + offset)
            minus, _ = step_map(walker, z - offset)
            if plus is None or minus is None:
                raise RuntimeError("a walker near the point fell")
            jac[:, i] = (plus - minus) / (2 * step)
        if np.linalg.norm(error) < tolerance:
            return TorsoGait(z, float(np.linalg.norm(error)), duration, np.linalg.eigvals(jac))
        z = z - np.linalg.solve(jac - np.eye(5), error)
    raise RuntimeError("Newton's method did not converge in 30 steps")
