"""The Gaussian-mixture DS wire models, LPV-DS and SEDS, and the readers of their public
parameter files (lpvDS-lib / ds-opt and LASA's ``ds_motion_generator`` YAML)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Self

import numpy as np
import yaml
from pydantic import AfterValidator, Field, ValidationError, model_validator

from pds.protocol.ds_fields import (
    MAX_DS_DIMENSION,
    SYMMETRY_RTOL,
    DSFileError,
    FiniteFloat,
    FloatArray,
    FrozenSpec,
    Matrix,
    Vector,
    as_matrix,
    as_stack,
    check_hurwitz,
    check_spd,
    format_values,
)
from pds.protocol.ds_potential import (
    AutoPotentialSpec,
    NoPotentialSpec,
    PotentialSpec,
    QuadraticPotentialSpec,
    check_potential_dim,
)
from pds.protocol.errors import describe_value, format_validation_error, syntax_error_detail

__all__ = ["MAX_COMPONENTS", "LPVDSSpec", "SEDSSpec"]

MAX_COMPONENTS = 64
"""Most Gaussian components K of an LPV-DS or SEDS model: as many as the compiled tick kernel
evaluates (`MAX_COMPONENTS` in server/control/_tick_kernel.c). The public models have 3 to 11,
and the LPV-DS learners (PC-GMM) seldom make more than 20."""

_SEDS_EQUILIBRIUM_RTOL = 1e-5
"""SEDS b_k = μ_ẋ,k − A_k μ_x,k accepted as zero relative to ‖μ_ẋ,k‖ + ‖A_k‖‖μ_x,k‖."""
_PRIOR_SUM_TOL = 1e-12
"""Priors already summing to 1 within this are kept as given (normalising is idempotent)."""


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


Priors = Annotated[
    list[FiniteFloat],
    Field(min_length=1, max_length=MAX_COMPONENTS),
    AfterValidator(_check_priors),
]
"""Mixture weights π_k, one per component: K ≤ `MAX_COMPONENTS`, normalised to sum 1."""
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


def _read_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a YAML parameter file; DSFileError if unreadable or not one."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise DSFileError(f"cannot read the file ({exc.strerror})", path) from exc
    except yaml.YAMLError as exc:
        raise DSFileError(f"not valid YAML ({syntax_error_detail(exc)})", path) from exc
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


def _file_array(data: Mapping[str, Any], key: str, n: int, path: str | Path) -> FloatArray:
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


_LPV_FILE_KEYS = {
    "priors": "Priors",
    "means": "Mu",
    "covariances": "Sigma",
    "A": "A",
    "attractor": "attractor",
}
_SEDS_FILE_KEYS = {"priors": "Priors", "means": "Mu", "covariances": "Sigma"}


def _unflatten(flat: FloatArray, k: int, n: int, layout: str) -> FloatArray:
    """k matrices n×n stored one after the other, each column-major (MATLAB) or row-major."""
    blocks = flat.reshape(k, n, n)
    return blocks.transpose(0, 2, 1) if layout == "column_major" else blocks


class _MixtureSpec(FrozenSpec):
    """What LPV-DS and SEDS share beyond their fields, which each declares itself (the order of
    a model's fields is its wire order): its sizes, and its validation from a parameter file."""

    if TYPE_CHECKING:
        priors: list[float]
        attractor: list[float]

    @property
    def dim(self) -> int:
        """State dimension M, of the position (SEDS's GMM is over 2M: position and velocity)."""
        return len(self.attractor)

    @property
    def n_components(self) -> int:
        """Number of Gaussian components K."""
        return len(self.priors)

    @classmethod
    def _from_file(
        cls,
        path: str | Path,
        file_keys: Mapping[str, str],
        potential: PotentialSpec | None,
        **arrays: FloatArray,
    ) -> Self:
        """The model of a parameter file's `arrays` (its fields, in order) and `potential`
        (None: "auto"); a failure is one line naming the file, the field and its file key."""
        fields: dict[str, Any] = {name: values.tolist() for name, values in arrays.items()}
        fields["potential"] = potential if potential is not None else AutoPotentialSpec()
        try:
            return cls.model_validate(fields)
        except ValidationError as err:
            detail = format_validation_error(err, fields)
            field = detail.split(":", 1)[0].split(".", 1)[0]
            if field in file_keys:
                detail += f" (file key {file_keys[field]})"
            raise DSFileError(detail, path) from err


class LPVDSSpec(_MixtureSpec):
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

    @model_validator(mode="after")
    def _check(self) -> LPVDSSpec:
        k, m = self.n_components, self.dim
        as_matrix(self.means, "means", k, m)
        sigma = as_stack(self.covariances, "covariances", k, m, m)
        a = as_stack(self.A, "A", k, m, m)
        for i in range(k):
            check_spd(sigma[i], f"covariances.{i}", f"covariance of component {i}")
        for i in range(k):
            check_hurwitz(a[i], f"A.{i}", f"matrix A_k of component {i}")
        check_potential_dim(self.potential, m)
        return self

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
        return cls._from_file(
            path,
            _LPV_FILE_KEYS,
            potential,
            priors=priors,
            means=mu,
            covariances=sigma,
            A=a,
            attractor=attractor,
        )


class SEDSSpec(_MixtureSpec):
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

    @model_validator(mode="after")
    def _check(self) -> SEDSSpec:
        k, m = self.n_components, self.dim
        mu = as_matrix(self.means, "means", k, 2 * m)
        sigma = as_stack(self.covariances, "covariances", k, 2 * m, 2 * m)
        for i in range(k):
            name = f"covariances.{i}"
            sxx = sigma[i, :m, :m]
            check_spd(sxx, name, f"position block Σ_xx = Σ[:M, :M] of component {i}")
            sdx, sxd = sigma[i, m:, :m], sigma[i, :m, m:]
            mismatch = float(np.max(np.abs(sdx - sxd.T)))
            if mismatch > SYMMETRY_RTOL * max(float(np.max(np.abs(sdx))), 1e-300):
                raise ValueError(
                    f"{name}: expected cross blocks Σ[M:, :M] = Σ[:M, M:]ᵀ (component {i}, a "
                    f"symmetric covariance), got a difference of up to {mismatch:.3g}"
                )
            a = sdx @ np.linalg.inv(sxx)
            eig_sym = np.linalg.eigvalsh(a + a.T)
            if not np.all(eig_sym < 0.0):
                raise ValueError(
                    f"{name}: expected A_k + A_kᵀ negative definite with A_k = Σ_ẋx Σ_xx⁻¹ "
                    f"(SEDS stability, component {i}), got eigenvalues {format_values(eig_sym)}"
                )
            b = mu[i, m:] - a @ mu[i, :m]
            tol = _SEDS_EQUILIBRIUM_RTOL * (
                np.linalg.norm(mu[i, m:]) + np.linalg.norm(a, 2) * np.linalg.norm(mu[i, :m])
            )
            if np.linalg.norm(b) > tol + 1e-12:
                raise ValueError(
                    f"means.{i}: expected μ_ẋ,k = A_k μ_x,k (SEDS's b_k = 0, so that x* is the "
                    f"equilibrium; component {i}), got b_k = {format_values(b)}"
                )
        check_potential_dim(self.potential, m)
        return self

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
        return cls._from_file(
            path,
            _SEDS_FILE_KEYS,
            potential,
            priors=priors,
            means=mu,
            covariances=sigma,
            attractor=attractor,
        )
