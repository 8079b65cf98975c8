"""Exceptions raised by simulator and hardware backends.

Every backend error derives from `BackendError`, so the runtime can catch one class at the seam
and stop the control loop cleanly whatever went wrong underneath.
"""

from __future__ import annotations


class BackendError(Exception):
    """Root of every error a backend raises on purpose."""


class BackendInputError(BackendError, ValueError):
    """An argument had the wrong shape, a non-finite entry or an out-of-range value.

    Also a `ValueError`, so generic input-checking code that expects one still catches it.
    """


class ModelLoadError(BackendError):
    """The robot model file is missing, invalid, or lacks something the backend needs."""


class SimulationDivergedError(BackendError):
    """The simulated state became non-finite (the integration blew up).

    Raised instead of letting the simulator silently reset itself, which would corrupt any
    energy bookkeeping done on the trajectory.
    """
