"""The state-varying damping matrix D = Q Λ Qᵀ with e_1 = f/‖f‖ (paper eq. 2), in N dimensions.

Two cases:

* λ_2 = … = λ_N: D = λ_2 I + (λ_1 − λ_2) w e_1e_1ᵀ is exact and needs no basis.
* distinct orthogonal eigenvalues: the orthogonal directions e_2..e_N are carried from tick to
  tick by Gram–Schmidt against the previous basis, so they turn continuously with f (no
  globally continuous orthogonal frame exists on the sphere, so some memory is unavoidable).

Near the attractor f → 0 and its direction is undefined; w = S(‖f‖/ε) (quintic smooth step)
blends D continuously to D₀ = λ̄ I, λ̄ the mean of λ_2..λ_N, so the commanded force −Dẋ never
jumps. For ‖f‖ ≥ ε the matrix is exactly the paper's. D is symmetric positive semi-definite for
every λ ≥ 0, which is all that passivity needs (the law uses the form −Dẋ + λ_1 f_C + β_R λ_1 f_R).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from pds.server.control.smooth_step import smooth_step

FloatArray = NDArray[np.float64]


def closed_form_gains(
    closed_form: tuple[float, float, float], speed_squared: float, flow_dot_velocity: float
) -> tuple[float, float]:
    """(λ̄, c) such that −D(f) ẋ = −λ̄ ẋ − c f for an isotropic D given as (λ̄, λ_1 − λ̄ [N·s/m],
    ε [m/s]), from ‖f‖² [m²/s²] and fᵀẋ [m²/s²]: c = (λ_1 − λ̄) w fᵀẋ / ‖f‖², w = S(‖f‖/ε)."""
    rest, along_excess, epsilon = closed_form
    relative_speed = math.sqrt(speed_squared) / epsilon
    # S(r) = 1 for r ≥ 1: the call is spared away from the attractor.
    weight = 1.0 if relative_speed >= 1.0 else smooth_step(relative_speed)
    if weight == 0.0:
        return rest, 0.0
    return rest, along_excess * weight * flow_dot_velocity / speed_squared


class DampingMatrix:
    """Builds D(f) tick by tick.

    Args:
        lambdas: λ_1..λ_N ≥ 0 [N·s/m]; λ_1 acts along f, the rest orthogonal to it.
        flow_speed_epsilon: ε [m/s], the DS speed below which D blends to λ̄ I.
    """

    def __init__(self, lambdas: FloatArray, flow_speed_epsilon: float) -> None:
        values = np.asarray(lambdas, dtype=float)
        if values.ndim != 1 or values.size == 0:
            raise ValueError(f"lambdas: need a vector of values ≥ 0, got {values}")
        self._epsilon = float(flow_speed_epsilon)
        self._lambdas = np.zeros(values.size)
        self._basis = np.eye(values.size)
        self.set_lambdas(values)

    def set_lambdas(self, lambdas: FloatArray) -> None:
        """New eigenvalues, keeping the carried basis (so D stays continuous in its directions)."""
        values = np.asarray(lambdas, dtype=float)
        if values.shape != self._lambdas.shape or np.any(values < 0.0):
            raise ValueError(f"lambdas: need {self._lambdas.size} values ≥ 0, got {values}")
        self._lambdas = values.copy()
        dim = values.size
        orthogonal = values[1:]
        self._isotropic = dim == 1 or bool(np.ptp(orthogonal) == 0.0)
        self._rest = float(orthogonal.mean()) if dim > 1 else float(values[0])
        self._along_excess = float(values[0]) - self._rest  # λ_1 − λ̄
        self._rest_matrix = self._rest * np.eye(dim)
        self.closed_form: tuple[float, float, float] | None = (
            (self._rest, self._along_excess, self._epsilon) if self._isotropic else None
        )
        """(λ̄, λ_1 − λ̄ [N·s/m], ε [m/s]): what `closed_form_gains` computes with, for the tick's
        kernel (tick_kernel.passive_ds_forces); None when the orthogonal eigenvalues differ."""

    @property
    def lambdas(self) -> FloatArray:
        """λ_1..λ_N [N·s/m] (a copy)."""
        return self._lambdas.copy()

    def carry_basis(self, other: DampingMatrix) -> None:
        """Continue from `other`'s carried basis (a new controller for the same DS: D does not
        jump when the orthogonal eigenvalues differ)."""
        if other._basis.shape == self._basis.shape:
            self._basis = other._basis.copy()

    def matrix(self, f: FloatArray) -> FloatArray:
        """D for the desired velocity f [m/s]; (N, N) [N·s/m]."""
        speed = float(np.sqrt(f @ f))
        weight = smooth_step(speed / self._epsilon)
        if weight == 0.0:
            return self._rest_matrix.copy()
        e1 = f / speed
        if self._isotropic:
            return self._rest_matrix + ((self._lambdas[0] - self._rest) * weight) * np.outer(e1, e1)
        exact = self._rotated_basis_matrix(e1)
        if weight == 1.0:
            return exact
        return weight * exact + (1.0 - weight) * self._rest_matrix

    def force(self, f: FloatArray, velocity: FloatArray) -> FloatArray:
        """−D(f) ẋ [N] for the desired velocity f [m/s] and velocity ẋ [m/s], shape (N,)."""
        gains = self.closed_form_gains(float(f.dot(f)), float(f.dot(velocity)))
        if gains is None:
            return -(self.matrix(f) @ velocity)
        rest, along = gains
        return -rest * velocity - along * f

    def closed_form_gains(
        self, speed_squared: float, flow_dot_velocity: float
    ) -> tuple[float, float] | None:
        """(λ̄, c) such that −D(f) ẋ = −λ̄ ẋ − c f, from ‖f‖² [m²/s²] and fᵀẋ [m²/s²], when the
        orthogonal eigenvalues are equal; None otherwise (D then needs the carried basis).

        The basis-free closed form: c = (λ_1 − λ̄) w fᵀẋ / ‖f‖², w = S(‖f‖/ε). Given as two
        scalars so that the control tick can apply it to a 3-vector of Python floats, several
        times faster than numpy's per-operation overhead at that size.
        """
        if self.closed_form is None:
            return None
        return closed_form_gains(self.closed_form, speed_squared, flow_dot_velocity)

    def _rotated_basis_matrix(self, e1: FloatArray) -> FloatArray:
        """Q Λ Qᵀ with Q from Gram–Schmidt of [e_1, previous e_2..e_N]."""
        dim = e1.size
        basis = np.empty((dim, dim))
        basis[:, 0] = e1
        for i in range(1, dim):
            # Normally the previous e_i; if f turned onto it within one tick, fall back to the
            # previous e_1 and then to the coordinate axes, whichever is independent enough.
            candidates = (self._basis[:, i], self._basis[:, 0], *np.eye(dim))
            for candidate in candidates:
                v = candidate - basis[:, :i] @ (basis[:, :i].T @ candidate)
                norm = float(np.sqrt(v @ v))
                if norm > 1e-6:
                    break
            basis[:, i] = v / norm
        self._basis = basis
        return (basis * self._lambdas) @ basis.T
