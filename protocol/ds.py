"""Wire models of the dynamical systems (DS) a task can submit, and loaders for public DS files.

A DS is a first-order autonomous velocity field ẋ = f(x) with one attractor x* [m] (or [rad] in
joint space), velocities in [m/s]. Four families, discriminated on the field ``type``:

- ``"linear"``:    f(x) = A (x − x*), A Hurwitz [1/s].
- ``"lpv"``:       LPV-DS (Figueroa & Billard), f(x) = Σ_k γ_k(x) A_k (x − x*),
  γ_k(x) = π_k N(x|μ_k, Σ_k) / Σ_j π_j N(x|μ_j, Σ_j).
- ``"seds"``:      SEDS (Khansari-Zadeh & Billard), a GMM over [x − x*; ẋ] and the velocity by
  Gaussian mixture regression (GMR), f(x) = Σ_k h_k(x) (μ_ẋ,k + Σ_ẋx,k Σ_xx,k⁻¹ (x − x* − μ_x,k)).
- ``"modulated"``: f(x) = M(x) f_0(x) with local rotations (LMDS) and ellipsoidal obstacles.

Every DS also names how its conservative part f_C = −∇V_C is extracted (``potential``); the
controller uses f = f_C + f_R with f_R = f − f_C (Kronander & Billard, passive interaction
control).

All numbers are JSON numbers: strings such as ``"1.5"`` or ``"nan"``, booleans, NaN and ±inf are
rejected. Shapes are checked across fields. Every message has the project's form
``<field path>: expected <what is accepted>, got <what was given>`` (see `pds.protocol.errors`);
the loaders raise `SpecError` with one such line prefixed by the file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
import yaml
from numpy.typing import NDArray
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from pds.protocol.errors import (
    SpecError,
    describe_value,
    format_validation_error,
    spec_error_from_validation,
)

__all__ = [
    "MAX_COMPONENTS",
    "MAX_DS_DIMENSION",
    "MAX_MODULATED_NESTING",
    "MAX_MODULATIONS",
    "AutoPotentialSpec",
    "DSFileError",
    "DSSpec",
    "EllipsoidObstacleSpec",
    "LPVDSSpec",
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

MAX_DS_DIMENSION = 3
"""Largest state dimension N of a DS. A pds DS moves the end effector's position, so a task
takes only N = 3 (`TaskSpec`); smaller N are for 1-D and 2-D studies of the models."""
MAX_COMPONENTS = 64
"""Most Gaussian components K of an LPV-DS or SEDS model: as many as the compiled tick kernel
evaluates (`MAX_COMPONENTS` in server/control/_tick_kernel.c). The public models have 3 to 11,
and the LPV-DS learners (PC-GMM) seldom make more than 20."""
MAX_MODULATIONS = 16
"""Most modulations of a modulated DS, its nested bases' included. Each one costs 7-10 µs of
the 1 ms tick (numpy, `ds_modulated.py`, measured on 2 Xeon cores), so 16 take about 150 µs."""
MAX_MODULATED_NESTING = 4
"""Most modulated DS inside one another (a modulated base of a modulated DS…)."""

FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite JSON number (ints accepted, strings/booleans/NaN/±inf rejected)."""
Vector = Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_DS_DIMENSION)]
"""A point or vector of the DS's space: N ≤ `MAX_DS_DIMENSION` entries."""
Matrix = Annotated[list[Vector], Field(min_length=1, max_length=MAX_DS_DIMENSION)]
"""An N×N matrix, N ≤ `MAX_DS_DIMENSION`."""
Priors = Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_COMPONENTS)]
"""Mixture weights π_k, one per component: K ≤ `MAX_COMPONENTS`."""
ComponentVectors = Annotated[list[Vector], Field(min_length=1, max_length=MAX_COMPONENTS)]
"""One N-vector per component (K×N)."""
MatrixStack = Annotated[list[Matrix], Field(min_length=1, max_length=MAX_COMPONENTS)]
"""One N×N matrix per component (K×N×N)."""
PhaseVector = Annotated[list[FiniteFloat], Field(min_length=1, max_length=2 * MAX_DS_DIMENSION)]
"""A vector of SEDS's phase space [x; ẋ]: 2N entries."""
PhaseMatrix = Annotated[list[PhaseVector], Field(min_length=1, max_length=2 * MAX_DS_DIMENSION)]
PhaseVectors = Annotated[list[PhaseVector], Field(min_length=1, max_length=MAX_COMPONENTS)]
"""One phase-space vector per component (K×2N)."""
PhaseMatrixStack = Annotated[list[PhaseMatrix], Field(min_length=1, max_length=MAX_COMPONENTS)]
"""One 2N×2N matrix per component (K×2N×2N)."""
Vector3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]

_SYMMETRY_RTOL = 1e-8
"""Relative tolerance |S − Sᵀ| ≤ rtol·max|S| accepted as symmetric (files print ~16 digits)."""
_SEDS_EQUILIBRIUM_RTOL = 1e-5
"""SEDS b_k = μ_ẋ,k − A_k μ_x,k accepted as zero relative to ‖μ_ẋ,k‖ + ‖A_k‖‖μ_x,k‖."""
_PRIOR_SUM_TOL = 1e-12
"""Priors already summing to 1 within this are kept as given (normalising is idempotent)."""
MIN_SPEED_SCALING = -0.99
"""Lowest LMDS speed scaling κ: 1 + κ ≥ 0.01 keeps M(x) invertible (no new equilibria)."""

_FloatArray = NDArray[np.float64]
_SpecT = TypeVar("_SpecT", bound=BaseModel)


class DSFileError(SpecError):
    """A DS file cannot be read or parsed, lacks a key, or has a key of the wrong length."""


class _Spec(BaseModel):
    """Immutable wire model; unknown fields are errors."""

    model_config = ConfigDict(frozen=True, extra="forbid")


# ---------------------------------------------------------------------------------------------
# Array checks shared by the models. Each raises ValueError("<field>: expected …, got …"), which
# `pds.protocol.errors.format_validation_error` joins with the model's location.


def _format_values(values: NDArray[Any]) -> str:
    """Eigenvalues as a short list, complex ones as a±bj."""
    items = []
    for v in np.asarray(values).ravel():
        z = complex(v)
        if abs(z.imag) > 1e-12 * max(1.0, abs(z)):
            items.append(f"{z.real:.4g}{z.imag:+.4g}j")
        else:
            items.append(f"{z.real:.4g}")
    return "[" + ", ".join(items) + "]"


def _matrix(rows: list[list[float]], name: str, n_rows: int, n_cols: int) -> _FloatArray:
    """`rows` as an (n_rows, n_cols) array, or ValueError naming `name` and the shape accepted."""
    if len(rows) != n_rows or any(len(r) != n_cols for r in rows):
        lengths = [len(r) for r in rows]
        raise ValueError(
            f"{name}: expected a {n_rows}×{n_cols} matrix ({n_rows} rows of {n_cols} numbers), "
            f"got {len(rows)} rows of lengths {lengths}"
        )
    return np.array(rows, dtype=np.float64)


def _stack(stack: list[list[list[float]]], name: str, k: int, n: int, m: int) -> _FloatArray:
    """`stack` as a (k, n, m) array, or ValueError naming `name` and the shape accepted."""
    if len(stack) != k:
        raise ValueError(
            f"{name}: expected K = {k} matrices of {n}×{m} (one per prior), got {len(stack)}"
        )
    return np.stack([_matrix(mat, f"{name}.{i}", n, m) for i, mat in enumerate(stack)])


def _check_length(values: list[float], name: str, n: int, why: str) -> None:
    if len(values) != n:
        raise ValueError(f"{name}: expected {n} entries ({why}), got {len(values)}")


def _check_square(rows: list[list[float]], name: str) -> _FloatArray:
    n = len(rows)
    if any(len(r) != n for r in rows):
        raise ValueError(
            f"{name}: expected a square matrix (N rows of N numbers), got {n} rows of lengths "
            f"{[len(r) for r in rows]}"
        )
    return np.array(rows, dtype=np.float64)


def _check_hurwitz(a: _FloatArray, name: str, what: str) -> None:
    """Every eigenvalue of `a` must have a negative real part (x* exponentially stable)."""
    eig = np.linalg.eigvals(a)
    if not np.all(eig.real < 0.0):
        raise ValueError(
            f"{name}: expected a Hurwitz {what} (every eigenvalue with real part < 0), "
            f"got eigenvalues {_format_values(eig)}"
        )


def _check_spd(s: _FloatArray, name: str, what: str) -> None:
    """`s` must be symmetric positive definite; `what` names the matrix in the message."""
    scale = float(np.max(np.abs(s))) if s.size else 0.0
    asymmetry = float(np.max(np.abs(s - s.T)))
    if asymmetry > _SYMMETRY_RTOL * max(scale, 1e-300):
        raise ValueError(
            f"{name}: expected a symmetric positive-definite {what}, got an asymmetric matrix "
            f"(max |S − Sᵀ| = {asymmetry:.3g})"
        )
    try:
        np.linalg.cholesky(0.5 * (s + s.T))
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(0.5 * (s + s.T))
        raise ValueError(
            f"{name}: expected a symmetric positive-definite {what}, "
            f"got eigenvalues {_format_values(eig)}"
        ) from None


# ---------------------------------------------------------------------------------------------
# Potentials: how f_C = −∇V_C is extracted.


class AutoPotentialSpec(_Spec):
    """Extract a quadratic potential from the DS itself, or none if it has no dissipative part.

    With J = ∂f/∂x at x* and J_s = (J + Jᵀ)/2: if J_s ≺ 0, V_C = −½ eᵀ J_s e and f_C = J_s e
    with e = x − x* (for a linear DS J = A); otherwise f_C ≡ 0. A Hurwitz J need not have a
    negative-definite symmetric part, so "auto" can resolve to "none".
    """

    type: Literal["auto"] = "auto"


class NoPotentialSpec(_Spec):
    """No conservative part: f_C ≡ 0, V_C ≡ 0, the whole of f goes through the energy tank."""

    type: Literal["none"] = "none"


class QuadraticPotentialSpec(_Spec):
    """V_C(x) = ½ (x − x*)ᵀ P (x − x*) [m²/s], f_C = −P (x − x*) [m/s].

    Attributes:
        P: N×N symmetric positive-definite matrix [1/s].
    """

    type: Literal["quadratic"] = "quadratic"
    P: Matrix

    @model_validator(mode="after")
    def _check_p(self) -> QuadraticPotentialSpec:
        _check_spd(_check_square(self.P, "P"), "P", "matrix (the potential's P [1/s])")
        return self

    @property
    def dim(self) -> int:
        """N, the size of P."""
        return len(self.P)


PotentialSpec = Annotated[
    AutoPotentialSpec | NoPotentialSpec | QuadraticPotentialSpec, Field(discriminator="type")
]
"""``{"type": "auto"}`` (default), ``{"type": "none"}`` or ``{"type": "quadratic", "P": …}``."""


def _check_potential_dim(potential: object, n: int) -> None:
    if isinstance(potential, QuadraticPotentialSpec) and potential.dim != n:
        raise ValueError(
            f"potential.P: expected a {n}×{n} matrix (the DS dimension N = {n}), "
            f"got {potential.dim}×{potential.dim}"
        )


# ---------------------------------------------------------------------------------------------
# Linear DS.


class LinearDSSpec(_Spec):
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
        a = _check_square(self.A, "A")
        _check_length(self.attractor, "attractor", len(self.A), "one per row of A")
        _check_hurwitz(a, "A", "matrix")
        _check_potential_dim(self.potential, self.dim)
        return self

    @property
    def dim(self) -> int:
        """State dimension N."""
        return len(self.attractor)


# ---------------------------------------------------------------------------------------------
# Gaussian-mixture DS (LPV-DS, SEDS) and their file loaders.


def _check_priors(priors: list[float]) -> list[float]:
    """π_k ≥ 0 with Σ π_k > 0; returns π normalised to sum 1 (unchanged if it already does)."""
    for i, p in enumerate(priors):
        if p < 0.0:
            raise ValueError(f"priors.{i}: expected a mixture weight ≥ 0, got {p:g}")
    total = math.fsum(priors)
    if not total > 0.0:
        raise ValueError("priors: expected at least one weight > 0 (a positive sum), got all 0")
    if abs(total - 1.0) <= _PRIOR_SUM_TOL:
        return priors
    return [p / total for p in priors]


def _read_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a YAML parameter file; DSFileError if unreadable or not one."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise DSFileError(f"cannot read the file ({exc.strerror})", path) from exc
    except yaml.YAMLError as exc:
        first_line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DSFileError(f"not valid YAML ({first_line})", path) from exc
    if not isinstance(data, dict):
        raise DSFileError(
            f"(top level): expected a mapping of keys to values, got {describe_value(data)}", path
        )
    return data


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _file_count(data: Mapping[str, Any], key: str, path: str | Path) -> int:
    """A positive whole number stored under `key`; files may write 9.0 for 9."""
    if key not in data:
        raise DSFileError(f"{key}: required key is missing (a positive whole number)", path)
    value = data[key]
    if not (_is_number(value) and math.isfinite(value) and value >= 1 and value == int(value)):
        raise DSFileError(
            f"{key}: expected a positive whole number (e.g. 9 or 9.0), got {describe_value(value)}",
            path,
        )
    return int(value)


def _file_array(data: Mapping[str, Any], key: str, n: int, path: str | Path) -> _FloatArray:
    """The flat list of `n` finite numbers under `key` (a bare number is accepted when n = 1)."""
    if key not in data:
        raise DSFileError(f"{key}: required key is missing (a list of {n} numbers)", path)
    value = data[key]
    if not isinstance(value, list):
        value = [value]
    if len(value) != n:
        raise DSFileError(f"{key}: expected a list of {n} numbers, got {len(value)}", path)
    for i, v in enumerate(value):
        if not (_is_number(v) and math.isfinite(v)):
            raise DSFileError(f"{key}.{i}: expected a finite number, got {describe_value(v)}", path)
    return np.array(value, dtype=np.float64)


def _scale(data: Mapping[str, Any], key: str, override: float | None, path: str | Path) -> float:
    """A positive multiplier: `override` if given, else ``data[key]``, else 1."""
    value = override if override is not None else data.get(key, 1.0)
    if not (_is_number(value) and math.isfinite(value) and value > 0):
        raise DSFileError(
            f"{key}: expected a positive finite number (default 1), got {describe_value(value)}",
            path,
        )
    return float(value)


def _validated(
    cls: type[_SpecT], fields: dict[str, Any], path: str | Path, file_keys: Mapping[str, str]
) -> _SpecT:
    """`cls(**fields)`; a failure is one line naming the file, the field and its file key."""
    try:
        return cls.model_validate(fields)
    except ValidationError as err:
        detail = format_validation_error(err, fields)
        field = detail.split(":", 1)[0].split(".", 1)[0]
        if field in file_keys:
            detail += f" (file key {file_keys[field]})"
        raise DSFileError(detail, path) from err


_LPV_FILE_KEYS = {
    "priors": "Priors",
    "means": "Mu",
    "covariances": "Sigma",
    "A": "A",
    "attractor": "attractor",
}
_SEDS_FILE_KEYS = {"priors": "Priors", "means": "Mu", "covariances": "Sigma"}


def _unflatten(flat: _FloatArray, k: int, n: int, layout: str) -> _FloatArray:
    """k matrices n×n stored one after the other, each column-major (MATLAB) or row-major."""
    blocks = flat.reshape(k, n, n)
    return blocks.transpose(0, 2, 1) if layout == "column_major" else blocks


class LPVDSSpec(_Spec):
    """LPV-DS: f(x) = Σ_k γ_k(x) A_k (x − x*).

    γ_k(x) = π_k N(x|μ_k, Σ_k) / Σ_j π_j N(x|μ_j, Σ_j), evaluated in log space.

    Attributes:
        priors: π_k ≥ 0, K entries, normalised to sum 1 on validation.
        means: μ_k, K×M [m], in the same frame as x.
        covariances: Σ_k, K×M×M symmetric positive definite [m²].
        A: A_k, K×M×M, each Hurwitz [1/s]. (LPV-DS learners enforce a common Lyapunov function,
            A_kᵀP + PA_k ≺ 0, which guarantees stability of the mixture; Hurwitz A_k alone is
            necessary but not sufficient, and is what can be checked without P.)
        attractor: x*, M entries [m].
        potential: "auto" uses the symmetric part of J = Σ_k γ_k(x*) A_k when it is ≺ 0.
    """

    type: Literal["lpv"] = "lpv"
    priors: Priors
    means: ComponentVectors
    covariances: MatrixStack
    A: MatrixStack
    attractor: Vector
    potential: PotentialSpec = Field(default_factory=AutoPotentialSpec)

    @field_validator("priors")
    @classmethod
    def _normalise_priors(cls, priors: list[float]) -> list[float]:
        return _check_priors(priors)

    @model_validator(mode="after")
    def _check(self) -> LPVDSSpec:
        k, m = self.n_components, self.dim
        _matrix(self.means, "means", k, m)
        sigma = _stack(self.covariances, "covariances", k, m, m)
        a = _stack(self.A, "A", k, m, m)
        for i in range(k):
            _check_spd(sigma[i], f"covariances.{i}", f"covariance of component {i}")
        for i in range(k):
            _check_hurwitz(a[i], f"A.{i}", f"matrix A_k of component {i}")
        _check_potential_dim(self.potential, m)
        return self

    @property
    def dim(self) -> int:
        """State dimension M."""
        return len(self.attractor)

    @property
    def n_components(self) -> int:
        """Number of Gaussian components K."""
        return len(self.priors)

    @classmethod
    def from_lpvds_file(
        cls,
        path: str | Path,
        layout: Literal["column_major", "row_major"] = "column_major",
        potential: AutoPotentialSpec | NoPotentialSpec | QuadraticPotentialSpec | None = None,
    ) -> LPVDSSpec:
        """Read an lpvDS-lib / ds-opt YAML file.

        Keys: ``K``, ``M`` (whole numbers, possibly written 9.0), ``Priors[K]``, ``Mu[K·M]``
        (component k's mean is ``Mu[k·M:(k+1)·M]``), ``Sigma[K·M·M]``, ``A[K·M·M]`` (each
        component's M×M block flattened column-major by the MATLAB writers, row-major by the
        Python port: choose with `layout`), ``attractor[M]``. Other keys (``x0_all``, ``dt``,
        ``name``) are ignored.

        Raises:
            DSFileError: the file cannot be read, a key is missing or has the wrong length, or
                the parameters fail validation (one line: file, field, check, file key).
        """
        if layout not in ("column_major", "row_major"):
            raise DSFileError(
                f"layout: expected 'column_major' or 'row_major', got {describe_value(layout)}",
                path,
            )
        data = _read_yaml_mapping(path)
        k = _file_count(data, "K", path)
        m = _file_count(data, "M", path)
        priors = _file_array(data, "Priors", k, path)
        mu = _file_array(data, "Mu", k * m, path).reshape(k, m)
        sigma = _unflatten(_file_array(data, "Sigma", k * m * m, path), k, m, layout)
        a = _unflatten(_file_array(data, "A", k * m * m, path), k, m, layout)
        attractor = _file_array(data, "attractor", m, path)
        fields = {
            "priors": priors.tolist(),
            "means": mu.tolist(),
            "covariances": sigma.tolist(),
            "A": a.tolist(),
            "attractor": attractor.tolist(),
            "potential": potential if potential is not None else AutoPotentialSpec(),
        }
        return _validated(cls, fields, path, _LPV_FILE_KEYS)


class SEDSSpec(_Spec):
    """SEDS: a GMM over ξ = [x − x*; ẋ] and the velocity by GMR.

    f(x) = Σ_k h_k(e) (μ_ẋ,k + Σ_ẋx,k Σ_xx,k⁻¹ (e − μ_x,k)), e = x − x*,
    h_k(e) = π_k N(e|μ_x,k, Σ_xx,k) / Σ_j π_j N(e|μ_x,j, Σ_xx,j).

    The GMM lives in the attractor frame (the target at the origin), as SEDS learns it and as the
    LASA ``ds_motion_generator`` evaluates it (it feeds x − x* to the GMR). With
    A_k = Σ_ẋx,k Σ_xx,k⁻¹, SEDS constrains b_k = μ_ẋ,k − A_k μ_x,k = 0 and A_k + A_kᵀ ≺ 0, so
    f(x) = Σ_k h_k(e) A_k e and V = ‖e‖² decreases along every trajectory; both constraints are
    checked here.

    Attributes:
        priors: π_k ≥ 0, K entries, normalised to sum 1 on validation.
        means: K×2M, [μ_x,k [m] (relative to x*); μ_ẋ,k [m/s]].
        covariances: K×2M×2M. GMR uses the blocks Σ_xx,k = Σ[:M, :M] (symmetric positive
            definite [m²]) and Σ_ẋx,k = Σ[M:, :M] [m²/s], which must equal Σ[:M, M:]ᵀ. The
            Σ_ẋẋ block is not used (LASA files store zeros there).
        attractor: x*, M entries [m].
        potential: "auto" uses the symmetric part of J = Σ_k h_k(0) A_k (always ≺ 0 for SEDS).
    """

    type: Literal["seds"] = "seds"
    priors: Priors
    means: PhaseVectors
    covariances: PhaseMatrixStack
    attractor: Vector
    potential: PotentialSpec = Field(default_factory=AutoPotentialSpec)

    @field_validator("priors")
    @classmethod
    def _normalise_priors(cls, priors: list[float]) -> list[float]:
        return _check_priors(priors)

    @model_validator(mode="after")
    def _check(self) -> SEDSSpec:
        k, m = self.n_components, self.dim
        mu = _matrix(self.means, "means", k, 2 * m)
        sigma = _stack(self.covariances, "covariances", k, 2 * m, 2 * m)
        for i in range(k):
            name = f"covariances.{i}"
            sxx = sigma[i, :m, :m]
            _check_spd(sxx, name, f"position block Σ_xx = Σ[:M, :M] of component {i}")
            sdx, sxd = sigma[i, m:, :m], sigma[i, :m, m:]
            mismatch = float(np.max(np.abs(sdx - sxd.T)))
            if mismatch > _SYMMETRY_RTOL * max(float(np.max(np.abs(sdx))), 1e-300):
                raise ValueError(
                    f"{name}: expected cross blocks Σ[M:, :M] = Σ[:M, M:]ᵀ (component {i}, a "
                    f"symmetric covariance), got a difference of up to {mismatch:.3g}"
                )
            a = sdx @ np.linalg.inv(sxx)
            eig_sym = np.linalg.eigvalsh(a + a.T)
            if not np.all(eig_sym < 0.0):
                raise ValueError(
                    f"{name}: expected A_k + A_kᵀ negative definite with A_k = Σ_ẋx Σ_xx⁻¹ "
                    f"(SEDS stability, component {i}), got eigenvalues {_format_values(eig_sym)}"
                )
            b = mu[i, m:] - a @ mu[i, :m]
            tol = _SEDS_EQUILIBRIUM_RTOL * (
                np.linalg.norm(mu[i, m:]) + np.linalg.norm(a, 2) * np.linalg.norm(mu[i, :m])
            )
            if np.linalg.norm(b) > tol + 1e-12:
                raise ValueError(
                    f"means.{i}: expected μ_ẋ,k = A_k μ_x,k (SEDS's b_k = 0, so that x* is the "
                    f"equilibrium; component {i}), got b_k = {_format_values(b)}"
                )
        _check_potential_dim(self.potential, m)
        return self

    @property
    def dim(self) -> int:
        """Position dimension M (the GMM has 2M)."""
        return len(self.attractor)

    @property
    def n_components(self) -> int:
        """Number of Gaussian components K."""
        return len(self.priors)

    @classmethod
    def from_seds_file(
        cls,
        path: str | Path,
        mu_scale: float | None = None,
        sigma_scale: float | None = None,
        potential: AutoPotentialSpec | NoPotentialSpec | QuadraticPotentialSpec | None = None,
    ) -> SEDSSpec:
        """Read a SEDS YAML file in the convention of LASA's ``ds_motion_generator``.

        Keys: ``K``, ``dim`` (= 2M, whole numbers possibly written 3.0), ``Priors[K]``,
        ``Mu[K·dim]`` (component k is ``Mu[k·dim:(k+1)·dim]`` = [μ_x; μ_ẋ]), ``Sigma[K·dim²]``
        (component k's dim×dim block row-major; files often store only the first M rows
        [Σ_xx Σ_xẋ] and zeros below, and the missing Σ_ẋx is completed as Σ_xẋᵀ), ``attractor``
        (2M entries [x*; ẋ*] with ẋ* = 0, or M entries). Optional ``Mu_scale`` and
        ``Sigma_scale`` (default 1) multiply Mu and Sigma, as that node does; `mu_scale` and
        `sigma_scale` override them. Mu and Sigma are in the attractor frame: the node
        evaluates the GMR at x − x* (its velocity ``scaling`` and ``trimming`` are runtime
        settings of that node, not part of the model, and are not applied).

        Evidence for this reading on the public files: with Mu per component every component
        satisfies SEDS's equilibrium constraint μ_ẋ,k = A_k μ_x,k to file rounding (‖b_k‖ ≈
        1e-5 against ‖μ_ẋ,k‖ ≈ 18) and A_k + A_kᵀ ≺ 0, while a per-dimension reading of Mu
        misses by tens of units; the stored rows of each Sigma block are its first M rows
        (the C++ reader takes Σ_xẋ from rows 0..M−1, columns M..2M−1); and the same GMM ships
        with three different attractors (Curve_go_left, free_ws, push_down), which only works
        if it is expressed relative to x* (the last two are in that repository, not here).

        Raises:
            DSFileError: the file cannot be read, a key is missing or has the wrong length,
                ẋ* ≠ 0, or the parameters fail validation (one line: file, field, check, key).
        """
        data = _read_yaml_mapping(path)
        k = _file_count(data, "K", path)
        d = _file_count(data, "dim", path)
        if d % 2:
            raise DSFileError(
                f"dim: expected an even number (2M: position and velocity), got {d}", path
            )
        m = d // 2
        priors = _file_array(data, "Priors", k, path)
        mu = _file_array(data, "Mu", k * d, path).reshape(k, d)
        sigma = _file_array(data, "Sigma", k * d * d, path).reshape(k, d, d)
        raw_attractor = data.get("attractor")
        n_attractor = d if isinstance(raw_attractor, list) and len(raw_attractor) == d else m
        attractor = _file_array(data, "attractor", n_attractor, path)
        if attractor.size == d:
            if np.any(attractor[m:] != 0.0):
                raise DSFileError(
                    f"attractor: expected a zero target velocity in entries {m}..{d - 1} (a point "
                    f"attractor), got {attractor[m:].tolist()}",
                    path,
                )
            attractor = attractor[:m]
        mu = mu * _scale(data, "Mu_scale", mu_scale, path)
        sigma = sigma * _scale(data, "Sigma_scale", sigma_scale, path)
        for i in range(k):
            lower, upper = sigma[i, m:, :m], sigma[i, :m, m:]
            if not np.any(lower):
                sigma[i, m:, :m] = upper.T
            elif not np.any(upper):
                sigma[i, :m, m:] = lower.T
        fields = {
            "priors": priors.tolist(),
            "means": mu.tolist(),
            "covariances": sigma.tolist(),
            "attractor": attractor.tolist(),
            "potential": potential if potential is not None else AutoPotentialSpec(),
        }
        return _validated(cls, fields, path, _SEDS_FILE_KEYS)


# ---------------------------------------------------------------------------------------------
# Modulated DS.


class LocalRotationSpec(_Spec):
    """LMDS local modulation M(x) = (1 + κ(x)) R(x) (Kronander, Khansari-Zadeh & Billard).

    With the C∞ bump w(x) = exp(1 − 1/(1 − r²)) for r = ‖x − c‖/radius < 1 and w = 0 beyond,
    R(x) rotates by w(x)·angle about `axis` and κ(x) = w(x)·speed_scaling. M = I outside the
    ball, so the DS is unchanged away from it; the attractor must lie outside the ball.
    |angle| < π/2 keeps fᵀf_0 > 0 and κ ≥ −0.99 keeps M invertible, so no equilibria appear.

    Attributes:
        center: c, 3 entries [m].
        radius: radius of the ball of influence [m], > 0.
        angle: rotation angle at the centre [rad], |angle| < π/2.
        axis: rotation axis (3 entries, any non-zero length; normalised).
        speed_scaling: κ at the centre, ≥ −0.99 (0: no speed change).
    """

    type: Literal["local_rotation"] = "local_rotation"
    center: Vector3
    radius: Annotated[FiniteFloat, Field(gt=0.0)]
    angle: FiniteFloat
    axis: Vector3
    speed_scaling: Annotated[FiniteFloat, Field(ge=MIN_SPEED_SCALING)] = 0.0

    @field_validator("angle")
    @classmethod
    def _angle_below_right_angle(cls, angle: float) -> float:
        if not abs(angle) < math.pi / 2:
            raise ValueError(
                f"angle: expected |angle| < π/2 = {math.pi / 2:.4f} rad (the flow keeps "
                f"fᵀf_0 > 0), got {angle:g}"
            )
        return angle

    @field_validator("axis")
    @classmethod
    def _nonzero_axis(cls, axis: list[float]) -> list[float]:
        if not math.hypot(*axis) > 0.0:
            raise ValueError(f"axis: expected a non-zero 3-vector (the rotation axis), got {axis}")
        return axis


class EllipsoidObstacleSpec(_Spec):
    """Obstacle modulation M(x) = E D E⁻¹ (Khansari-Zadeh & Billard 2012; Huber et al. 2019).

    Γ(x) = ‖(x − c) ⊘ a‖ (Γ = 1 on the surface, > 1 outside). E = [n, t_1 … t_{N−1}] with
    n = ∇Γ/‖∇Γ‖ and t_i an orthonormal tangent basis, D = diag(λ_ref, λ_tan, …),
    λ_ref = 1 − 1/Γ^{1/ρ}, λ_tan = 1 + 1/Γ^{1/ρ}. On the surface the normal velocity vanishes,
    so integral curves stay outside. Several obstacles are combined with Khansari's weights.

    Attributes:
        center: c, N entries [m].
        semi_axes: a, N entries [m], each > 0 (equal entries: a sphere).
        rho: reactivity ρ ≥ 1 (larger: the obstacle is felt from farther away).
    """

    type: Literal["ellipsoid_obstacle"] = "ellipsoid_obstacle"
    center: Vector
    semi_axes: Annotated[
        list[Annotated[FiniteFloat, Field(gt=0.0)]],
        Field(min_length=1, max_length=MAX_DS_DIMENSION),
    ]
    rho: Annotated[FiniteFloat, Field(ge=1.0)] = 1.0

    @model_validator(mode="after")
    def _check(self) -> EllipsoidObstacleSpec:
        _check_length(self.semi_axes, "semi_axes", len(self.center), "one per entry of center")
        return self

    def gamma(self, x: list[float]) -> float:
        """Γ(x) = ‖(x − c) ⊘ a‖ at a point x [m]."""
        return float(
            np.linalg.norm((np.asarray(x) - np.asarray(self.center)) / np.asarray(self.semi_axes))
        )


ModulationSpec = Annotated[LocalRotationSpec | EllipsoidObstacleSpec, Field(discriminator="type")]
"""``{"type": "local_rotation", …}`` or ``{"type": "ellipsoid_obstacle", …}``."""


class ModulatedDSSpec(_Spec):
    """f(x) = M(x) f_0(x): a base DS reshaped by modulations.

    Local rotations are applied first, in the order given, then all obstacles together:
    M(x) = M_obstacles(x) M_rot,n(x) ⋯ M_rot,1(x). Since every M(x*) is invertible and
    f_0(x*) = 0, x* stays the equilibrium.

    Attributes:
        base: the DS f_0 (any DS type, including another modulated DS).
        modulations: local rotations and ellipsoidal obstacles.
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
            else:
                _check_length(mod.center, f"{name}.center", n, "the DS dimension")
                gamma = mod.gamma(target)
                if not gamma > 1.0:
                    raise ValueError(
                        f"{name}: expected the attractor outside the ellipsoid obstacle "
                        f"(Γ(x*) > 1), got Γ(x*) = {gamma:.4g}"
                    )
        _check_potential_dim(self.potential, n)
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
    def attractor(self) -> list[float]:
        """x* [m], the base DS's attractor."""
        return self.base.attractor


DSSpec = Annotated[
    LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec, Field(discriminator="type")
]
"""Any DS, discriminated on ``type``: "linear", "lpv", "seds" or "modulated"."""

ModulatedDSSpec.model_rebuild()

ds_spec_adapter: TypeAdapter[LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec] = TypeAdapter(
    DSSpec, config=ConfigDict(title="DSSpec")
)
"""Validates a mapping or JSON into the right DS model."""

_SUFFIXES = {".json": "json", ".yaml": "yaml", ".yml": "yaml"}


def parse_ds_spec(
    data: Any, source: str | Path | None = None
) -> LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec:
    """Validate a parsed DS document; SpecError (one line naming the field) if invalid."""
    try:
        return ds_spec_adapter.validate_python(data)
    except ValidationError as err:
        raise spec_error_from_validation(err, data, source) from err


def load_ds_spec(
    data: Mapping[str, Any] | str | Path,
) -> LinearDSSpec | LPVDSSpec | SEDSSpec | ModulatedDSSpec:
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
        first_line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DSFileError(f"not valid {kind.upper()} ({first_line})", path) from exc
    return parse_ds_spec(parsed, path)
