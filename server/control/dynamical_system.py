"""The dynamical-system contract: a velocity field split into conservative and rest."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class DSValue(NamedTuple):
    """A DS evaluated at one point, f = f_c + f_r with f_c = −∇V_C.

    Attributes:
        f: Desired velocity, shape (N,) [m/s].
        f_c: Conservative part −∇V_C, shape (N,) [m/s].
        f_r: Non-conservative rest f − f_c, shape (N,) [m/s].
        potential: V_C at the point [m²/s] (λ_1 V_C is in joules when λ_1 is in N·s/m).
    """

    f: FloatArray
    f_c: FloatArray
    f_r: FloatArray
    potential: float


class DynamicalSystem(ABC):
    """A first-order autonomous DS ẋ = f(x) with a single attractor."""

    @property
    @abstractmethod
    def dim(self) -> int:
        """State dimension N."""

    @property
    @abstractmethod
    def attractor(self) -> FloatArray:
        """The attractor x*, shape (N,) [m]."""

    @abstractmethod
    def evaluate(self, x: FloatArray) -> DSValue:
        """f, f_c, f_r and V_C at `x`, shape (N,) [m]."""

    def velocity(self, x: FloatArray) -> FloatArray:
        """f(x) alone; subclasses may override with a cheaper path."""
        return self.evaluate(x).f

    def distance_to_goal(self, x: FloatArray) -> float:
        """How far `x` is from where the flow goes [m]: the attractor, for a DS with one (a
        limit cycle's is the distance to its circle)."""
        return float(np.linalg.norm(x - self.attractor))
