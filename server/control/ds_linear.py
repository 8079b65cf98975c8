"""Linear DS f(x) = A (x − x*), and the quadratic conservative split every evaluator shares.

The passive-DS controller needs f = f_C + f_R with f_C = −∇V_C. All evaluators here use a
quadratic potential V_C = ½ eᵀ P e, e = x − x*, P ≻ 0 [1/s], so f_C = −P e exactly, or none
(f_C ≡ 0). The potential is chosen from a `PotentialSpec`:

- "quadratic": the given P;
- "none":      no conservative part;
- "auto":      P = −J_s with J_s = (J + Jᵀ)/2 the symmetric part of the DS Jacobian at x*, if
               J_s ≺ 0; else none. For a linear DS J = A, so V_C = −½ eᵀ A_s e and f_R = A_w e
               with A_w = (A − Aᵀ)/2.
"""

from __future__ import annotations

from abc import abstractmethod

import numpy as np
from numpy.typing import ArrayLike

from pds.protocol.ds import (
    AutoPotentialSpec,
    LinearDSSpec,
    NoPotentialSpec,
    PotentialSpec,
    QuadraticPotentialSpec,
)
from pds.server.control import tick_kernel
from pds.server.control.dynamical_system import DSValue, DynamicalSystem, FloatArray

__all__ = ["LinearDS", "QuadraticSplitDS", "as_vector", "resolve_potential"]


def as_vector(values: ArrayLike, name: str, n: int | None = None) -> FloatArray:
    """`values` as a finite float64 vector (of length `n` if given), or ValueError naming it."""
    v = np.array(values, dtype=np.float64)
    if v.ndim != 1 or (n is not None and v.shape[0] != n) or v.size == 0:
        expected = f"{n} entries" if n is not None else "a non-empty vector"
        raise ValueError(f"{name}: expected {expected}, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected finite numbers only, got {v.tolist()}")
    return v


def resolve_potential(potential: PotentialSpec, jacobian: FloatArray) -> FloatArray | None:
    """P [1/s] of V_C = ½ eᵀ P e for `potential`, or None for f_C ≡ 0.

    Args:
        potential: the requested extraction.
        jacobian: J = ∂f/∂x at the attractor, shape (N, N) [1/s] (used by "auto").
    """
    if isinstance(potential, NoPotentialSpec):
        return None
    if isinstance(potential, QuadraticPotentialSpec):
        p = np.array(potential.P, dtype=np.float64)
        if p.shape != jacobian.shape:
            raise ValueError(
                f"potential.P: expected a {jacobian.shape[0]}×{jacobian.shape[0]} matrix (the DS "
                f"dimension), got shape {p.shape}"
            )
        return 0.5 * (p + p.T)
    if not isinstance(potential, AutoPotentialSpec):
        raise ValueError(f"potential: expected an auto, none or quadratic spec, got {potential!r}")
    j_sym = 0.5 * (jacobian + jacobian.T)
    if not np.all(np.isfinite(j_sym)) or np.max(np.linalg.eigvalsh(j_sym)) >= 0.0:
        return None
    return -j_sym


_FLOAT64 = np.dtype(np.float64)


class QuadraticSplitDS(DynamicalSystem):
    """A DS with attractor x* whose conservative part comes from a quadratic potential.

    Subclasses implement `flow(x, e)`, f at x with e = x − x* precomputed. Then
    f_C = −P e, V_C = ½ eᵀ P e [m²/s] and f_R = f − f_C (or f_C = 0, V_C = 0 without P).
    """

    def __init__(self, attractor: FloatArray) -> None:
        self._attractor = attractor
        self._p: FloatArray | None = None
        self._neg_p: FloatArray | None = None

    def _set_potential(self, potential: PotentialSpec) -> None:
        """Resolve `potential` once the field is ready (needs `jacobian_at_attractor`)."""
        p = resolve_potential(potential, self.jacobian_at_attractor())
        self._p = p
        self._neg_p = None if p is None else -p

    @property
    def dim(self) -> int:
        """State dimension N."""
        return int(self._attractor.shape[0])

    @property
    def attractor(self) -> FloatArray:
        """x*, shape (N,) [m] (a copy)."""
        return self._attractor.copy()

    @property
    def potential_matrix(self) -> FloatArray | None:
        """P [1/s] of V_C = ½ (x − x*)ᵀ P (x − x*), or None when f_C ≡ 0 (a copy)."""
        return None if self._p is None else self._p.copy()

    @abstractmethod
    def flow(self, x: FloatArray, e: FloatArray) -> FloatArray:
        """f(x), shape (N,) [m/s], given x and e = x − x* (shape (N,) [m], not modified)."""

    @abstractmethod
    def jacobian_at_attractor(self) -> FloatArray:
        """J = ∂f/∂x at x*, shape (N, N) [1/s]."""

    def velocity(self, x: FloatArray) -> FloatArray:
        """f(x) [m/s] without the split; `x` shape (N,) [m]. Where the tick's kernel evaluates
        the DS whole, its f (to the bit: the kernel's sums round unlike numpy's)."""
        whole = self._whole_evaluation(x)
        if whole is not None:
            return whole[0]
        return self.flow(x, x - self._attractor)

    def evaluate(self, x: FloatArray) -> DSValue:
        """f, f_C = −P e, f_R = f − f_C and V_C = ½ eᵀ P e at `x`, shape (N,) [m]."""
        whole = self._whole_evaluation(x)
        if whole is not None:
            # tuple.__new__(T, values): the NamedTuple T(*values) at 40 % of the cost of calling T
            # (whose __new__ is a Python function); once a tick, or more.
            return tuple.__new__(DSValue, whole)
        e = x - self._attractor
        f = self.flow(x, e)
        neg_p = self._neg_p
        if neg_p is None:
            return tuple.__new__(DSValue, (f, np.zeros_like(f), f.copy(), 0.0))
        f_c, f_r, potential = tick_kernel.quadratic_split(e, f, neg_p)  # compiled, or numpy
        return tuple.__new__(DSValue, (f, f_c, f_r, potential))

    def _whole_evaluation(
        self, x: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, float] | None:
        """(f, f_C, f_R, V_C) at x in one call of the tick's kernel, for a float64 array x (the
        tick's is) and a split; None otherwise, or where the subclass has no such call."""
        neg_p = self._neg_p
        if neg_p is None or type(x) is not np.ndarray or x.dtype is not _FLOAT64:
            return None
        return self._evaluate_whole(x, neg_p)

    def _evaluate_whole(
        self, x: FloatArray, neg_p: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, float] | None:
        """What a subclass whose flow the kernel computes returns for `_whole_evaluation`."""
        return None


class LinearDS(QuadraticSplitDS):
    """f(x) = A (x − x*), A Hurwitz [1/s].

    Args:
        A: (N, N) Hurwitz matrix [1/s].
        attractor: x*, (N,) [m].
        potential: the split; "auto" takes V_C = −½ eᵀ A_s e when A_s = (A + Aᵀ)/2 ≺ 0.
    """

    def __init__(
        self,
        A: ArrayLike,
        attractor: ArrayLike,
        potential: PotentialSpec | None = None,
    ) -> None:
        x_star = as_vector(attractor, "attractor")
        a = np.array(A, dtype=np.float64)
        n = x_star.shape[0]
        if a.shape != (n, n) or not np.all(np.isfinite(a)):
            raise ValueError(f"A: expected a finite {n}×{n} matrix, got shape {a.shape}")
        eig = np.linalg.eigvals(a)
        if not np.all(eig.real < 0.0):
            raise ValueError(
                f"A: expected a Hurwitz matrix (every eigenvalue with real part < 0), "
                f"got eigenvalues {eig.tolist()}"
            )
        super().__init__(x_star)
        self._a = a
        self._set_potential(potential if potential is not None else AutoPotentialSpec())

    @classmethod
    def from_spec(cls, spec: LinearDSSpec) -> LinearDS:
        """The evaluator of a validated `LinearDSSpec`."""
        return cls(spec.A, spec.attractor, spec.potential)

    @property
    def matrix(self) -> FloatArray:
        """A [1/s] (a copy)."""
        return self._a.copy()

    def flow(self, x: FloatArray, e: FloatArray) -> FloatArray:
        """f = A e [m/s]."""
        return self._a.dot(e)

    def _evaluate_whole(
        self, x: FloatArray, neg_p: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, float]:
        return tick_kernel.linear_split(x, self._attractor, self._a, neg_p)

    def jacobian_at_attractor(self) -> FloatArray:
        """J = A [1/s]."""
        return self._a.copy()
