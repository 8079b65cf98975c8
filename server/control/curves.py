"""DS integral curves: the one integrator of the project (classical RK4).

Used for the baseline's moving reference (one step per tick), the nominal curve of a run's
figure, and the visualiser's streamlines.
"""

from __future__ import annotations

import numpy as np

from pds.server.control.dynamical_system import DynamicalSystem, FloatArray


def rk4_step(ds: DynamicalSystem, x: FloatArray, dt: float) -> FloatArray:
    """x after `dt` [s] along the DS, by one classical RK4 step."""
    f = ds.velocity
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def integrate_curve(
    ds: DynamicalSystem,
    start: FloatArray,
    seconds: float,
    dt: float,
    arrived_m: float | None = None,
) -> FloatArray:
    """The DS integral curve from `start`, shape (steps + 1, N) [m]; with `arrived_m`, it ends
    early once within that distance of the attractor, and at the first non-finite point."""
    steps = max(1, round(seconds / dt))
    curve = np.empty((steps + 1, start.size))
    x = start.astype(float).copy()
    curve[0] = x
    for i in range(1, steps + 1):
        x = rk4_step(ds, x, dt)
        if arrived_m is not None:
            if not np.isfinite(x).all():
                return curve[:i]
            curve[i] = x
            if np.linalg.norm(x - ds.attractor) < arrived_m:
                return curve[: i + 1]
        else:
            curve[i] = x
    return curve
