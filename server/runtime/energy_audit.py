"""The energy audit: the product's proof of passivity, kept tick by tick.

    W(t) = ½q̇ᵀM(q)q̇ + (controller potential) + s,      residual(t) = W(t) − W(0) − E_supplied(t)

where E_supplied is the work done on the robot through its input ports (virtual or physical
forces), `Σ τ_eᵀΔq`, exact for forces held constant over each period. A passive loop keeps the
residual ≤ 0 up to numerical error; the tolerance is max(1e-2 J, 0.1 % of (W(0) + the energy that
entered through the ports)).
"""

from __future__ import annotations

from typing import NamedTuple

from pds.server.control.task_space import EnergyState

ABSOLUTE_TOLERANCE_J = 1e-2
RELATIVE_TOLERANCE = 1e-3
TOLERANCE_RULE = "max(1e-2 J, 1e-3 * (W(0) + energy that entered through the ports))"


class AuditSample(NamedTuple):
    """One tick of the audit, all [J]."""

    kinetic_J: float
    potential_J: float
    tank_J: float
    storage_J: float
    supplied_J: float
    dissipated_J: float
    generated_J: float
    tank_deficit_J: float
    residual_J: float


class EnergyAudit:
    """Accumulates port work and checks the storage against it."""

    def __init__(self) -> None:
        self._initial_storage_J: float | None = None
        self._supplied_J = 0.0
        self._entered_J = 0.0
        self._max_residual_J = float("-inf")

    def record(self, kinetic_J: float, energy: EnergyState, port_work_J: float) -> AuditSample:
        """Add the last period's port work [J] and audit the current tick."""
        self._supplied_J += port_work_J
        if port_work_J > 0.0:
            self._entered_J += port_work_J
        storage = kinetic_J + energy.potential_J + energy.tank_J
        if self._initial_storage_J is None:
            self._initial_storage_J = storage
        residual = storage - self._initial_storage_J - self._supplied_J
        self._max_residual_J = max(self._max_residual_J, residual)
        return AuditSample(
            kinetic_J=kinetic_J,
            potential_J=energy.potential_J,
            tank_J=energy.tank_J,
            storage_J=storage,
            supplied_J=self._supplied_J,
            dissipated_J=energy.dissipated_J,
            generated_J=energy.generated_J,
            tank_deficit_J=energy.tank_deficit_J,
            residual_J=residual,
        )

    @property
    def initial_storage_J(self) -> float:
        """W(0) [J] (0 before the first tick)."""
        return self._initial_storage_J or 0.0

    @property
    def max_residual_J(self) -> float:
        """The largest residual seen [J]."""
        return self._max_residual_J

    @property
    def entered_J(self) -> float:
        """Energy that entered through the ports, counting only positive work [J]."""
        return self._entered_J

    @property
    def tolerance_J(self) -> float:
        """The residual bound a passive run must keep [J] (see TOLERANCE_RULE)."""
        return max(
            ABSOLUTE_TOLERANCE_J, RELATIVE_TOLERANCE * (self.initial_storage_J + self._entered_J)
        )

    @property
    def passive(self) -> bool:
        """Whether every residual so far stayed within the tolerance."""
        return self._max_residual_J <= self.tolerance_J
