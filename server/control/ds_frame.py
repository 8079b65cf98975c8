"""A DS expressed in a task frame placed in the world: x_local = Rᵀ(x − p), f = R f_local.

Learned models come in the frame of the setup they were recorded in; placing that frame in the
world reuses them on another robot or table. A rigid transform keeps the split exact: the
potential is V_C(x_local), and f_C = R f_C,local = −∇_x V_C since R is orthonormal.
"""

from __future__ import annotations

import numpy as np

from pds.server.control.dynamical_system import DSValue, DynamicalSystem, FloatArray


class FramedDS(DynamicalSystem):
    """`local` evaluated in a frame with origin `origin` [m] and orientation `rotation`
    (world_R_frame, (3, 3)), both in world coordinates."""

    def __init__(self, local: DynamicalSystem, origin: FloatArray, rotation: FloatArray) -> None:
        self._local = local
        self._origin = np.asarray(origin, dtype=float)
        self._rotation = np.asarray(rotation, dtype=float)
        self._attractor = self._origin + self._rotation @ local.attractor

    @property
    def dim(self) -> int:
        return self._local.dim

    @property
    def attractor(self) -> FloatArray:
        return self._attractor.copy()

    def evaluate(self, x: FloatArray) -> DSValue:
        rotation = self._rotation
        local = self._local.evaluate(rotation.T @ (x - self._origin))
        return DSValue(
            rotation @ local.f, rotation @ local.f_c, rotation @ local.f_r, local.potential
        )

    def velocity(self, x: FloatArray) -> FloatArray:
        return self._rotation @ self._local.velocity(self._rotation.T @ (x - self._origin))

    def distance_to_goal(self, x: FloatArray) -> float:
        return self._local.distance_to_goal(self._rotation.T @ (x - self._origin))
