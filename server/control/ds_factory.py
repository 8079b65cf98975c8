"""Build the evaluator of a validated DS spec: `build_ds(spec) -> DynamicalSystem`."""

from __future__ import annotations

from pds.protocol.ds import (
    AnyDSSpec,
    EllipsoidObstacleSpec,
    GPModulationSpec,
    LimitCycleDSSpec,
    LinearDSSpec,
    LocalRotationSpec,
    LPVDSSpec,
    ModulatedDSSpec,
    SEDSSpec,
)
from pds.server.control.ds_limit_cycle import LimitCycleDS
from pds.server.control.ds_linear import LinearDS, QuadraticSplitDS
from pds.server.control.ds_lpv import LPVDS
from pds.server.control.ds_modulated import (
    EllipsoidObstacles,
    GPModulation,
    LocalRotation,
    ModulatedDS,
)
from pds.server.control.ds_seds import SEDS
from pds.server.control.dynamical_system import DynamicalSystem

__all__ = ["build_ds", "build_point_ds"]


def build_ds(spec: AnyDSSpec) -> DynamicalSystem:
    """The evaluator of `spec` (one of the `DSSpec` models), with its potential resolved.

    All precomputation (Cholesky factors, the potential's P) happens here, never per call.

    Raises:
        TypeError: `spec` is not a DS spec model.
    """
    if isinstance(spec, LimitCycleDSSpec):
        return LimitCycleDS.from_spec(spec)
    return build_point_ds(spec)


def build_point_ds(spec: LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec) -> QuadraticSplitDS:
    """The evaluator of a DS with an attractor point (every family but the limit cycle), with
    its quadratic split.

    Raises:
        TypeError: `spec` is not such a DS spec model.
    """
    if isinstance(spec, LinearDSSpec):
        return LinearDS.from_spec(spec)
    if isinstance(spec, LPVDSSpec):
        return LPVDS.from_spec(spec)
    if isinstance(spec, SEDSSpec):
        return SEDS.from_spec(spec)
    if isinstance(spec, ModulatedDSSpec):
        rotations: list[LocalRotation | GPModulation] = []
        for m in spec.modulations:
            if isinstance(m, LocalRotationSpec):
                rotations.append(LocalRotation.from_spec(m))
            elif isinstance(m, GPModulationSpec):
                rotations.append(GPModulation.from_spec(m, spec.attractor))
        obstacle_specs = [m for m in spec.modulations if isinstance(m, EllipsoidObstacleSpec)]
        obstacles = EllipsoidObstacles.from_specs(obstacle_specs) if obstacle_specs else None
        base = spec.base
        if isinstance(base, LimitCycleDSSpec):  # the model refuses it; for the type checker
            raise TypeError("a modulated DS's base must have an attractor point")
        return ModulatedDS(build_point_ds(base), rotations, obstacles, spec.potential)
    raise TypeError(
        "spec must be a LinearDSSpec, LPVDSSpec, SEDSSpec or ModulatedDSSpec; "
        f"got {type(spec).__name__}"
    )
