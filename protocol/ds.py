"""Wire models of the dynamical systems (DS) a task can submit, and loaders for public DS files.

A DS is a first-order autonomous velocity field ẋ = f(x) with one attractor x* [m] (or [rad] in
joint space), velocities in [m/s]. Four families, discriminated on the field ``type``:

- ``"linear"``:    f(x) = A (x − x*), A Hurwitz [1/s].
- ``"lpv"``:       LPV-DS (Figueroa & Billard), f(x) = Σ_k γ_k(x) A_k (x − x*),
  γ_k(x) = π_k N(x|μ_k, Σ_k) / Σ_j π_j N(x|μ_j, Σ_j).
- ``"seds"``:      SEDS (Khansari-Zadeh & Billard), a GMM over [x − x*; ẋ] and the velocity by
  Gaussian mixture regression (GMR), f(x) = Σ_k h_k(x) (μ_ẋ,k + Σ_ẋx,k Σ_xx,k⁻¹ (x − x* − μ_x,k)).
- ``"modulated"``: f(x) = M(x) f_0(x) with local rotations (LMDS), learned GP modulations
  (LMDS) and ellipsoidal obstacles.
- ``"limit_cycle"``: a circle traversed at a set speed (polishing, wiping), in
  `ds_limit_cycle`.

Every DS also names how its conservative part f_C = −∇V_C is extracted (``potential``); the
controller uses f = f_C + f_R with f_R = f − f_C (Kronander & Billard, passive interaction
control).

All numbers are JSON numbers: strings such as ``"1.5"`` or ``"nan"``, booleans, NaN and ±inf are
rejected. Shapes are checked across fields. Every message has the project's form
``<field path>: expected <what is accepted>, got <what was given>`` (see `pds.protocol.errors`);
the loaders raise `SpecError` with one such line prefixed by the file.

This module holds the linear and modulated DS, the union `DSSpec` and its loaders, and is where
every DS model is imported from. The others live in modules of their own: the Gaussian
mixtures and their file readers in `ds_mixture`, the modulations in `ds_modulation`, the
potentials in `ds_potential`, and the field types and array checks they share in `ds_fields`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from pds.protocol.ds_fields import (
    MAX_DS_DIMENSION,
    DSFileError,
    FrozenSpec,
    Matrix,
    Vector,
    check_hurwitz,
    check_length,
    check_square,
)
from pds.protocol.ds_limit_cycle import LimitCycleDSSpec
from pds.protocol.ds_mixture import MAX_COMPONENTS, LPVDSSpec, SEDSSpec
from pds.protocol.ds_modulation import (
    MAX_GP_POINTS,
    MAX_GP_REACH,
    EllipsoidObstacleSpec,
    GPModulationSpec,
    LocalRotationSpec,
    ModulationSpec,
)
from pds.protocol.ds_potential import (
    AutoPotentialSpec,
    NoPotentialSpec,
    PotentialSpec,
    QuadraticPotentialSpec,
    check_potential_dim,
)
from pds.protocol.errors import spec_error_from_validation, syntax_error_detail

__all__ = [
    "MAX_COMPONENTS",
    "MAX_DS_DIMENSION",
    "MAX_GP_POINTS",
    "MAX_MODULATED_NESTING",
    "MAX_MODULATIONS",
    "AnyDSSpec",
    "AutoPotentialSpec",
    "DSFileError",
    "DSSpec",
    "EllipsoidObstacleSpec",
    "GPModulationSpec",
    "LPVDSSpec",
    "LimitCycleDSSpec",
    "LinearDSSpec",
    "LocalRotationSpec",
    "ModulatedDSSpec",
    "ModulationSpec",
    "NoPotentialSpec",
    "PotentialSpec",
    "QuadraticPotentialSpec",
    "SEDSSpec",
    "ds_spec_adapter",
    "load_ds_spec",
    "parse_ds_spec",
]

MAX_MODULATIONS = 16
"""Most modulations of a modulated DS, its nested bases' included. Each one costs 7-10 µs of
the 1 ms tick (numpy, `ds_modulated.py`, measured on 2 Xeon cores), so 16 take about 150 µs."""
MAX_MODULATED_NESTING = 4
"""Most modulated DS inside one another (a modulated base of a modulated DS…)."""


# ---------------------------------------------------------------------------------------------
# Linear DS.


class LinearDSSpec(FrozenSpec):
    """f(x) = A (x − x*).

    Attributes:
        A: N×N Hurwitz matrix [1/s] (all eigenvalue real parts < 0).
        attractor: x*, N entries [m].
        potential: how f_C is extracted; "auto" uses A_s = (A + Aᵀ)/2 when A_s ≺ 0.
    """

    type: Literal["linear"] = "linear"
    A: Matrix
    attractor: Vector
    potential: PotentialSpec = Field(default_factory=AutoPotentialSpec)

    @model_validator(mode="after")
    def _check(self) -> LinearDSSpec:
        a = check_square(self.A, "A")
        check_length(self.attractor, "attractor", len(self.A), "one per row of A")
        check_hurwitz(a, "A", "matrix")
        check_potential_dim(self.potential, self.dim)
        return self

    @property
    def dim(self) -> int:
        """State dimension N."""
        return len(self.attractor)


# ---------------------------------------------------------------------------------------------
# Modulated DS.


class ModulatedDSSpec(FrozenSpec):
    """f(x) = M(x) f_0(x): a base DS reshaped by modulations.

    Local rotations and GP modulations are applied first, in the order given, then all
    obstacles together: M(x) = M_obstacles(x) M_rot,n(x) ⋯ M_rot,1(x). Since every M(x*) is
    invertible and f_0(x*) = 0, x* stays the equilibrium.

    Attributes:
        base: the DS f_0 (any DS type, including another modulated DS).
        modulations: local rotations, GP (learned LMDS) modulations and ellipsoidal obstacles.
        potential: how f_C of the modulated field is extracted ("auto": symmetric part of its
            Jacobian at x*; the base's own potential is not used).
    """

    type: Literal["modulated"] = "modulated"
    base: DSSpec
    modulations: Annotated[list[ModulationSpec], Field(max_length=MAX_MODULATIONS)] = Field(
        default_factory=list
    )
    potential: PotentialSpec = Field(default_factory=AutoPotentialSpec)

    @model_validator(mode="after")
    def _check(self) -> ModulatedDSSpec:
        if isinstance(self.base, LimitCycleDSSpec):
            raise ValueError(
                "base: expected a DS with an attractor point (linear, lpv, seds, modulated), "
                "got a limit_cycle: its modulations are not defined"
            )
        if self.nesting > MAX_MODULATED_NESTING:
            raise ValueError(
                f"base: expected at most {MAX_MODULATED_NESTING} modulated DS inside one "
                f"another, got {self.nesting}"
            )
        if self.total_modulations > MAX_MODULATIONS:
            raise ValueError(
                f"modulations: expected at most {MAX_MODULATIONS} modulations in all (the "
                f"nested bases' included: each costs the 1 ms tick 7-10 µs), got "
                f"{self.total_modulations}"
            )
        if self.total_gp_points > MAX_GP_POINTS:
            raise ValueError(
                f"modulations: expected at most {MAX_GP_POINTS} GP training points in all (the "
                f"nested bases' included: the 1 ms tick evaluates them all), got "
                f"{self.total_gp_points}"
            )
        n, target = self.dim, self.attractor
        for i, mod in enumerate(self.modulations):
            name = f"modulations.{i}"
            if isinstance(mod, LocalRotationSpec):
                if n != 3:
                    raise ValueError(
                        f"{name}: expected a 3-D base DS for a local_rotation, got N = {n}"
                    )
                distance = math.dist(target, mod.center)
                if distance < mod.radius:
                    raise ValueError(
                        f"{name}: expected the attractor outside the rotation's ball "
                        f"(‖x* − center‖ ≥ radius = {mod.radius:.4g} m), "
                        f"got ‖x* − center‖ = {distance:.4g} m"
                    )
            elif isinstance(mod, GPModulationSpec):
                if mod.dim != n:
                    raise ValueError(
                        f"{name}.inputs: expected points of {n} entries (the DS dimension), "
                        f"got {mod.dim}"
                    )
                reach = max(math.dist(target, point) for point in mod.inputs)
                if not reach <= MAX_GP_REACH:
                    raise ValueError(
                        f"{name}.inputs: expected every point within {MAX_GP_REACH:g} m of the "
                        f"attractor, got one {reach:.4g} m away"
                    )
            else:
                check_length(mod.center, f"{name}.center", n, "the DS dimension")
                gamma = mod.gamma(target)
                if not gamma > 1.0:
                    raise ValueError(
                        f"{name}: expected the attractor outside the ellipsoid obstacle "
                        f"(Γ(x*) > 1), got Γ(x*) = {gamma:.4g}"
                    )
        check_potential_dim(self.potential, n)
        return self

    @property
    def dim(self) -> int:
        """State dimension N (the base's)."""
        return self.base.dim

    @property
    def nesting(self) -> int:
        """How many modulated DS this one is, counting itself and its modulated bases."""
        base = self.base
        return 1 + (base.nesting if isinstance(base, ModulatedDSSpec) else 0)

    @property
    def total_modulations(self) -> int:
        """Its modulations and those of its modulated bases."""
        base = self.base
        inner = base.total_modulations if isinstance(base, ModulatedDSSpec) else 0
        return len(self.modulations) + inner

    @property
    def total_gp_points(self) -> int:
        """The training points of its GP modulations and of its modulated bases'."""
        base = self.base
        inner = base.total_gp_points if isinstance(base, ModulatedDSSpec) else 0
        own = sum(m.points for m in self.modulations if isinstance(m, GPModulationSpec))
        return own + inner

    @property
    def attractor(self) -> list[float]:
        """x* [m], the base DS's attractor."""
        return self.base.attractor


AnyDSSpec = LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec | LimitCycleDSSpec
"""Any of the DS models (the validated form of `DSSpec`)."""

DSSpec = Annotated[AnyDSSpec, Field(discriminator="type")]
"""Any DS, discriminated on ``type``: "linear", "lpv", "seds", "modulated" or "limit_cycle"."""

ModulatedDSSpec.model_rebuild()

ds_spec_adapter: TypeAdapter[AnyDSSpec] = TypeAdapter(DSSpec, config=ConfigDict(title="DSSpec"))
"""Validates a mapping or JSON into the right DS model."""

_SUFFIXES = {".json": "json", ".yaml": "yaml", ".yml": "yaml"}


def parse_ds_spec(data: Any, source: str | Path | None = None) -> AnyDSSpec:
    """Validate a parsed DS document; SpecError (one line naming the field) if invalid."""
    try:
        return ds_spec_adapter.validate_python(data)
    except ValidationError as err:
        raise spec_error_from_validation(err, data, source) from err


def load_ds_spec(
    data: Mapping[str, Any] | str | Path,
) -> AnyDSSpec:
    """Validate a DS definition given as a mapping, or read it from a .json/.yaml/.yml file.

    The file holds the model's own fields (``{"type": "linear", "A": …}``), not an lpvDS/SEDS
    parameter file: for those use `LPVDSSpec.from_lpvds_file` / `SEDSSpec.from_seds_file`.

    Raises:
        SpecError: the file cannot be read or parsed, has another suffix, or the definition is
            invalid; the one-line message starts with the file (if any) and the field path.
    """
    if isinstance(data, Mapping):
        return parse_ds_spec(data)
    path = Path(data)
    kind = _SUFFIXES.get(path.suffix.lower())
    if kind is None:
        raise DSFileError(
            f"expected a {', '.join(sorted(_SUFFIXES))} file, got suffix {path.suffix!r}", path
        )
    try:
        text = path.read_text()
    except OSError as exc:
        raise DSFileError(f"cannot read the file ({exc.strerror})", path) from exc
    try:
        parsed = json.loads(text) if kind == "json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise DSFileError(f"not valid {kind.upper()} ({syntax_error_detail(exc)})", path) from exc
    return parse_ds_spec(parsed, path)
