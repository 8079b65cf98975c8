"""The limit-cycle DS's evaluator (the model, its formulas and split: protocol.ds_limit_cycle).

On Python floats: the DS is 3-D, and for three entries float arithmetic is several times faster
than numpy's per-call overhead (controller_terms.Vector3).
"""

from __future__ import annotations

import math

import numpy as np

from pds.protocol.ds_limit_cycle import LimitCycleDSSpec
from pds.server.control.dynamical_system import DSValue, DynamicalSystem, FloatArray


class LimitCycleDS(DynamicalSystem):
    """A circle of radius R about c in the plane normal to n, at the speed v."""

    def __init__(
        self,
        center: FloatArray,
        axis: FloatArray,
        radius_m: float,
        speed_m_per_s: float,
        radial_rate_per_s: float,
        axial_rate_per_s: float,
    ) -> None:
        axis = np.asarray(axis, dtype=float)
        self._center = np.asarray(center, dtype=float)
        self._axis = axis / np.linalg.norm(axis)
        self._radius = float(radius_m)
        self._omega = float(speed_m_per_s) / self._radius
        self._radial = float(radial_rate_per_s)
        self._axial = float(axial_rate_per_s)

    @classmethod
    def from_spec(cls, spec: LimitCycleDSSpec) -> LimitCycleDS:
        return cls(
            np.asarray(spec.center),
            np.asarray(spec.axis),
            spec.radius_m,
            spec.speed_m_per_s,
            spec.radial_rate_per_s,
            spec.axial_rate_per_s,
        )

    @property
    def dim(self) -> int:
        return 3

    @property
    def attractor(self) -> FloatArray:
        """The circle's centre [m]."""
        return self._center.copy()

    @property
    def radius_m(self) -> float:
        return self._radius

    def evaluate(self, x: FloatArray) -> DSValue:
        nx, ny, nz = self._axis.tolist()
        ex, ey, ez = (x - self._center).tolist()
        h = nx * ex + ny * ey + nz * ez
        px, py, pz = ex - h * nx, ey - h * ny, ez - h * nz
        r2 = px * px + py * py + pz * pz
        r2_circle = self._radius * self._radius
        radial = -self._radial * (r2 - r2_circle) / (2.0 * r2_circle)
        axial = -self._axial * h
        omega = self._omega
        f_c = np.array(
            (radial * px + axial * nx, radial * py + axial * ny, radial * pz + axial * nz)
        )
        f_r = np.array(
            (omega * (ny * pz - nz * py), omega * (nz * px - nx * pz), omega * (nx * py - ny * px))
        )
        potential = (
            self._radial * (r2 - r2_circle) ** 2 / (8.0 * r2_circle) + 0.5 * self._axial * h * h
        )
        return DSValue(f_c + f_r, f_c, f_r, potential)

    def distance_to_goal(self, x: FloatArray) -> float:
        return self.distance_to_cycle(x)

    def distance_to_cycle(self, x: FloatArray) -> float:
        """How far `x` is from the circle [m]."""
        e = x - self._center
        h = float(self._axis.dot(e))
        r = float(np.linalg.norm(e - h * self._axis))
        return math.hypot(r - self._radius, h)
