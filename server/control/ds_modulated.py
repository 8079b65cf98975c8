"""Modulated DS f(x) = M(x) f_0(x): LMDS local rotations and ellipsoidal obstacles.

- Local rotation (Kronander, Khansari-Zadeh & Billard, LMDS): M(x) = (1 + κ(x)) R(x) with
  R(x) the rotation by θ(x) = w(x) θ_0 about a unit axis u (Rodrigues,
  R = I + sin θ [u]_× + (1 − cos θ) [u]_×²) and κ(x) = w(x) κ_0. The weight is the C∞ bump
  w(x) = exp(1 − 1/(1 − r²)), r = ‖x − c‖/radius, for r < 1 and 0 beyond, so M = I outside the
  ball and the base DS is unchanged there.
- Ellipsoidal obstacles (Khansari-Zadeh & Billard 2012; Huber, Billard & Slotine 2019):
  Γ_j(x) = ‖(x − c_j) ⊘ a_j‖, normal n_j = ∇Γ_j/‖∇Γ_j‖ ∝ (x − c_j) ⊘ a_j²,
  M_j = E D E⁻¹ with E = [n_j, tangents] orthonormal, so M_j = λ_tan I + (λ_ref − λ_tan) n_j n_jᵀ,
  λ_ref = 1 − ω_j/Γ_j^{1/ρ_j}, λ_tan = 1 + ω_j/Γ_j^{1/ρ_j}.
  Several obstacles use Khansari's weights ω_j = Π_{i≠j} (Γ_i − 1)/((Γ_j − 1) + (Γ_i − 1)):
  on obstacle j's surface ω_j = 1 and every other M_i = I, so the normal velocity there is 0 and
  integral curves cannot enter. Inside (Γ < 1, reachable only when pushed in) Γ is floored at
  ½ so the gains stay bounded.

Order: M(x) = M_obstacles(x) M_rot,n(x) ⋯ M_rot,1(x), obstacles last so nothing rotates the flow
back into them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from pds.protocol.ds import (
    AutoPotentialSpec,
    EllipsoidObstacleSpec,
    LocalRotationSpec,
    PotentialSpec,
)
from pds.server.control.ds_linear import QuadraticSplitDS, as_vector
from pds.server.control.dynamical_system import DynamicalSystem, FloatArray

__all__ = ["EllipsoidObstacles", "LocalRotation", "ModulatedDS"]

_GAMMA_FLOOR = 0.5
"""Γ used inside an obstacle is at least this, bounding |λ| ≤ 1 + 2^{1/ρ} ≤ 3."""
_JACOBIAN_STEP = 1e-6
"""Central-difference step for ∂f/∂x at x* [m] (relative to max(1, ‖x*‖))."""


class LocalRotation:
    """M(x) = (1 + w(x) κ_0) R(w(x) θ_0) on the ball ‖x − c‖ < radius, I elsewhere (3-D).

    Args:
        center: c, shape (3,) [m].
        radius: [m], > 0.
        angle: θ_0 [rad].
        axis: rotation axis, shape (3,), non-zero (normalised here).
        speed_scaling: κ_0 > −1.
    """

    def __init__(
        self,
        center: ArrayLike,
        radius: float,
        angle: float,
        axis: ArrayLike,
        speed_scaling: float = 0.0,
    ) -> None:
        self._center = as_vector(center, "center", 3)
        u = as_vector(axis, "axis", 3)
        norm = float(np.linalg.norm(u))
        if not norm > 0.0:
            raise ValueError(f"axis: expected a non-zero 3-vector, got {u.tolist()}")
        if not (math.isfinite(radius) and radius > 0.0):
            raise ValueError(f"radius: expected a finite number > 0 [m], got {radius}")
        if not (math.isfinite(speed_scaling) and speed_scaling > -1.0):
            raise ValueError(f"speed_scaling: expected a finite number > −1, got {speed_scaling}")
        if not math.isfinite(angle):
            raise ValueError(f"angle: expected a finite number [rad], got {angle}")
        u = u / norm
        self._skew = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
        self._skew2 = self._skew @ self._skew
        self._radius = float(radius)
        self._inv_radius2 = 1.0 / (float(radius) ** 2)
        self._angle = float(angle)
        self._kappa = float(speed_scaling)

    @classmethod
    def from_spec(cls, spec: LocalRotationSpec) -> LocalRotation:
        """The modulation of a validated `LocalRotationSpec`."""
        return cls(spec.center, spec.radius, spec.angle, spec.axis, spec.speed_scaling)

    @property
    def center(self) -> FloatArray:
        """c [m] (a copy)."""
        return self._center.copy()

    @property
    def radius(self) -> float:
        """Radius of the ball of influence [m]."""
        return self._radius

    def weight(self, x: FloatArray) -> float:
        """w(x) ∈ [0, 1]: 1 at the centre, 0 on and outside the sphere, C∞."""
        d = x - self._center
        r2 = float(d @ d) * self._inv_radius2
        return math.exp(1.0 - 1.0 / (1.0 - r2)) if r2 < 1.0 else 0.0

    def apply(self, x: FloatArray, v: FloatArray) -> FloatArray:
        """M(x) v; returns `v` itself outside the ball."""
        w = self.weight(x)
        if w == 0.0:
            return v
        theta = w * self._angle
        scale = 1.0 + w * self._kappa
        return scale * (
            v + math.sin(theta) * (self._skew @ v) + (1.0 - math.cos(theta)) * (self._skew2 @ v)
        )


class EllipsoidObstacles:
    """The combined modulation of J ellipsoidal obstacles in ℝᴺ.

    Args:
        centers: c_j, shape (J, N) [m].
        semi_axes: a_j, shape (J, N) [m], > 0.
        rho: ρ_j ≥ 1, shape (J,).
    """

    def __init__(self, centers: ArrayLike, semi_axes: ArrayLike, rho: ArrayLike) -> None:
        c = np.array(centers, dtype=np.float64)
        a = np.array(semi_axes, dtype=np.float64)
        r = np.array(rho, dtype=np.float64).reshape(-1)
        if c.ndim != 2 or a.shape != c.shape or r.shape != (c.shape[0],) or c.shape[0] == 0:
            raise ValueError(
                "centers, semi_axes, rho: expected shapes (J, N), (J, N) and (J,) with J ≥ 1, "
                f"got {c.shape}, {a.shape} and {r.shape}"
            )
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(a)) and np.all(np.isfinite(r))):
            raise ValueError("centers, semi_axes, rho: expected finite numbers, got NaN or ±inf")
        if np.any(a <= 0.0) or np.any(r < 1.0):
            raise ValueError(
                f"semi_axes, rho: expected semi-axes > 0 [m] and rho ≥ 1, got {a.tolist()} and "
                f"{r.tolist()}"
            )
        self._centers = c
        self._inv_axes = 1.0 / a
        self._rows = [
            (c[j].copy(), 1.0 / a[j], 1.0 / (a[j] * a[j]), 1.0 / float(r[j]))
            for j in range(c.shape[0])
        ]

    @classmethod
    def from_specs(cls, specs: Sequence[EllipsoidObstacleSpec]) -> EllipsoidObstacles:
        """The modulation of validated `EllipsoidObstacleSpec`s (at least one)."""
        return cls([s.center for s in specs], [s.semi_axes for s in specs], [s.rho for s in specs])

    @property
    def n_obstacles(self) -> int:
        """J."""
        return int(self._centers.shape[0])

    @property
    def dim(self) -> int:
        """N."""
        return int(self._centers.shape[1])

    def gamma(self, x: FloatArray) -> FloatArray:
        """Γ_j(x) = ‖(x − c_j) ⊘ a_j‖, shape (J,): 1 on the surface, > 1 outside."""
        z = (x - self._centers) * self._inv_axes
        return np.sqrt(np.sum(z * z, axis=1))

    @staticmethod
    def weights(gamma: Sequence[float]) -> list[float]:
        """Khansari's ω_j = Π_{i≠j} (Γ_i − 1)/((Γ_j − 1) + (Γ_i − 1)), with Γ − 1 floored at 0.

        ω_j = 1 on obstacle j's surface and 0 on the others'; one obstacle: ω = 1.
        """
        if len(gamma) == 1:
            return [1.0]
        g = [max(v - 1.0, 0.0) for v in gamma]
        touching = [v == 0.0 for v in g]
        if any(touching):
            count = float(sum(touching))
            return [1.0 / count if t else 0.0 for t in touching]
        out = []
        for j, gj in enumerate(g):
            w = 1.0
            for i, gi in enumerate(g):
                if i != j:
                    w *= gi / (gj + gi)
            out.append(w)
        return out

    def apply(self, x: FloatArray, v: FloatArray) -> FloatArray:
        """M(x) v = Π_j (λ_tan,j I + (λ_ref,j − λ_tan,j) n_j n_jᵀ) v.

        With b_j = ω_j / max(Γ_j, ½)^{1/ρ_j}: λ_tan = 1 + b_j, λ_ref − λ_tan = −2 b_j.
        """
        offsets = []
        gammas = []
        for center, inv_a, _, _ in self._rows:
            d = x - center
            z = d * inv_a
            offsets.append(d)
            gammas.append(math.sqrt(float(z @ z)))
        omega = self.weights(gammas)
        out = v
        for (_, _, inv_a2, inv_rho), d, gamma, w in zip(
            self._rows, offsets, gammas, omega, strict=True
        ):
            if w == 0.0:
                continue
            b = w * max(gamma, _GAMMA_FLOOR) ** (-inv_rho)
            grad = d * inv_a2
            norm2 = float(grad @ grad)
            if norm2 > 0.0:
                out = (1.0 + b) * out - (2.0 * b * float(grad @ out) / norm2) * grad
            else:
                scaled = (1.0 + b) * out
                scaled[0] = (1.0 - b) * out[0]
                out = scaled
        return out


class ModulatedDS(QuadraticSplitDS):
    """f(x) = M(x) f_0(x), M = M_obstacles M_rot,n ⋯ M_rot,1.

    Args:
        base: f_0, any DS.
        rotations: local rotations, applied in order (3-D bases only).
        obstacles: ellipsoidal obstacles, applied last, or None.
        potential: the split of the modulated f; "auto" uses the symmetric part of its Jacobian
            at x* (central differences; J = M(x*) J_0 since f_0(x*) = 0).

    Raises:
        ValueError: dimension mismatch, or the attractor inside a rotation ball or an obstacle.
    """

    def __init__(
        self,
        base: DynamicalSystem,
        rotations: Sequence[LocalRotation] = (),
        obstacles: EllipsoidObstacles | None = None,
        potential: PotentialSpec | None = None,
    ) -> None:
        x_star = np.array(base.attractor, dtype=np.float64)
        n = x_star.shape[0]
        for i, rot in enumerate(rotations):
            if n != 3:
                raise ValueError(f"rotations.{i}: expected a 3-D base DS, got N = {n}")
            distance = float(np.linalg.norm(x_star - rot.center))
            if distance < rot.radius:
                raise ValueError(
                    f"rotations.{i}: expected the attractor outside the rotation ball "
                    f"(‖x* − center‖ ≥ radius = {rot.radius:.4g} m), got {distance:.4g} m"
                )
        if obstacles is not None:
            if obstacles.dim != n:
                raise ValueError(
                    f"obstacles: expected {n}-D obstacles (the base's N), got {obstacles.dim}"
                )
            gamma = obstacles.gamma(x_star)
            if not np.all(gamma > 1.0):
                raise ValueError(
                    f"obstacles: expected the attractor outside every obstacle (Γ(x*) > 1), "
                    f"got Γ(x*) = {gamma.tolist()}"
                )
        super().__init__(x_star)
        self._base = base
        self._rotations = tuple(rotations)
        self._obstacles = obstacles
        self._set_potential(potential if potential is not None else AutoPotentialSpec())

    @property
    def base(self) -> DynamicalSystem:
        """f_0."""
        return self._base

    def modulate(self, x: FloatArray, v: FloatArray) -> FloatArray:
        """M(x) v for a velocity `v` at `x` [m]."""
        for rot in self._rotations:
            v = rot.apply(x, v)
        if self._obstacles is not None:
            v = self._obstacles.apply(x, v)
        return v

    def flow(self, x: FloatArray, e: FloatArray) -> FloatArray:
        """f = M(x) f_0(x) [m/s]."""
        return self.modulate(x, self._base.velocity(x))

    def jacobian_at_attractor(self) -> FloatArray:
        """J = ∂f/∂x at x* by central differences [1/s]."""
        x_star = self._attractor
        n = x_star.shape[0]
        h = _JACOBIAN_STEP * max(1.0, float(np.max(np.abs(x_star))))
        jac = np.empty((n, n))
        for i in range(n):
            step = np.zeros(n)
            step[i] = h
            forward = self.velocity(x_star + step)
            backward = self.velocity(x_star - step)
            jac[:, i] = (forward - backward) / (2.0 * h)
        return jac
