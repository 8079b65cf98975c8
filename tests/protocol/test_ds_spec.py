"""DS wire models: validation messages, the public lpvDS / SEDS file conventions, round trips."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from pds.protocol.ds import (
    AutoPotentialSpec,
    DSFileError,
    EllipsoidObstacleSpec,
    LinearDSSpec,
    LocalRotationSpec,
    LPVDSSpec,
    ModulatedDSSpec,
    NoPotentialSpec,
    QuadraticPotentialSpec,
    SEDSSpec,
    ds_spec_adapter,
    load_ds_spec,
)
from pds.protocol.errors import SpecError
from tests.conftest import SHARED_DATA, needs_shared_data

DATA = SHARED_DATA
LPV_FILES = [DATA / "lpvDS" / "CShape-top-pqlf.yml", DATA / "lpvDS" / "sink-pqlf.yml"]
SEDS_FILE = DATA / "seDS" / "Curve_go_left.yml"

I3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
NEG_I3 = [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]


def _linear(**overrides: Any) -> dict[str, Any]:
    data: dict[str, Any] = {"type": "linear", "A": NEG_I3, "attractor": [0.5, 0.0, 0.3]}
    data.update(overrides)
    return data


def _lpv(**overrides: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "type": "lpv",
        "priors": [0.5, 0.5],
        "means": [[0.1, 0.0, 0.0], [0.3, 0.0, 0.0]],
        "covariances": [I3, I3],
        "A": [NEG_I3, [[-2.0, 1.0, 0.0], [-1.0, -2.0, 0.0], [0.0, 0.0, -1.0]]],
        "attractor": [0.0, 0.0, 0.0],
    }
    data.update(overrides)
    return data


def _error_text(data: dict[str, Any]) -> str:
    """The one-line SpecError message for an invalid DS document."""
    with pytest.raises(SpecError) as info:
        load_ds_spec(data)
    text = str(info.value)
    assert "\n" not in text
    return text


# ---------------------------------------------------------------------------------------------
# Linear DS validation.


def test_linear_spec_accepts_hurwitz_and_defaults_to_auto_potential() -> None:
    spec = load_ds_spec(_linear())
    assert isinstance(spec, LinearDSSpec)
    assert spec.potential == AutoPotentialSpec()
    assert spec.dim == 3


def test_linear_spec_rejects_non_square_a() -> None:
    text = _error_text(_linear(A=[[-1.0, 0.0, 0.0], [0.0, -1.0]]))
    assert text == "A: expected a square matrix (N rows of N numbers), got 2 rows of lengths [3, 2]"


def test_linear_spec_rejects_attractor_of_wrong_length() -> None:
    text = _error_text(_linear(attractor=[0.0, 0.0]))
    assert text == "attractor: expected 3 entries (one per row of A), got 2"


def test_linear_spec_rejects_non_hurwitz_a_and_lists_eigenvalues() -> None:
    text = _error_text(_linear(A=[[0.5, 2.0, 0.0], [-2.0, 0.5, 0.0], [0.0, 0.0, -1.0]]))
    assert text == (
        "A: expected a Hurwitz matrix (every eigenvalue with real part < 0), "
        "got eigenvalues [0.5+2j, 0.5-2j, -1]"
    )


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_linear_spec_rejects_non_finite_numbers(bad: float) -> None:
    text = _error_text(_linear(A=[[-1.0, bad, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]))
    assert text == f"A.0.1: input should be a finite number, got {bad}"


@pytest.mark.parametrize("bad", ["nan", "inf", "1.5", True])
def test_linear_spec_rejects_strings_and_booleans_as_numbers(bad: object) -> None:
    text = _error_text(_linear(attractor=[0.0, bad, 0.0]))
    assert text == f"attractor.1: input should be a valid number, got {bad!r}"


def test_nan_in_json_is_rejected() -> None:
    text = '{"type": "linear", "A": [[NaN]], "attractor": [0.0]}'
    with pytest.raises(ValidationError) as info:
        ds_spec_adapter.validate_json(text)
    assert "finite number" in str(info.value)


def test_unknown_fields_and_types_are_rejected() -> None:
    assert _error_text(_linear(gain=3.0)).startswith("gain: unknown field")
    text = _error_text({"type": "spline"})
    assert (
        text
        == "type: expected one of 'linear', 'lpv', 'seds', 'modulated', 'limit_cycle', got 'spline'"
    )


def test_specs_are_frozen() -> None:
    spec = LinearDSSpec(A=NEG_I3, attractor=[0.0, 0.0, 0.0])
    with pytest.raises(ValidationError):
        spec.attractor = [1.0, 0.0, 0.0]  # type: ignore[misc]


# ---------------------------------------------------------------------------------------------
# Potentials.


def test_quadratic_potential_must_be_symmetric_positive_definite() -> None:
    bad_p = {"type": "quadratic", "P": [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]}
    text = _error_text(_linear(potential=bad_p))
    assert text == (
        "potential.P: expected a symmetric positive-definite matrix (the potential's P [1/s]), "
        "got eigenvalues [-1, 1, 1]"
    )
    asym = {"type": "quadratic", "P": [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}
    assert "got an asymmetric matrix" in _error_text(_linear(potential=asym))


def test_quadratic_potential_must_match_the_ds_dimension() -> None:
    text = _error_text(_linear(potential={"type": "quadratic", "P": [[1.0, 0.0], [0.0, 1.0]]}))
    assert text == "potential.P: expected a 3×3 matrix (the DS dimension N = 3), got 2×2"


def test_potential_kinds_parse() -> None:
    assert load_ds_spec(_linear(potential={"type": "none"})).potential == NoPotentialSpec()
    spec = load_ds_spec(_linear(potential={"type": "quadratic", "P": I3}))
    assert isinstance(spec.potential, QuadraticPotentialSpec)
    text = _error_text(_linear(potential={"type": "cubic"}))
    assert text == "potential.type: expected one of 'auto', 'none', 'quadratic', got 'cubic'"


# ---------------------------------------------------------------------------------------------
# LPV-DS validation.


def test_lpv_spec_normalises_priors() -> None:
    spec = load_ds_spec(_lpv(priors=[1.0, 3.0]))
    assert isinstance(spec, LPVDSSpec)
    assert spec.priors == [0.25, 0.75]


def test_lpv_spec_rejects_negative_prior() -> None:
    text = _error_text(_lpv(priors=[0.5, -0.5]))
    assert text == "priors.1: expected a mixture weight ≥ 0, got -0.5"


def test_lpv_spec_rejects_all_zero_priors() -> None:
    text = _error_text(_lpv(priors=[0.0, 0.0]))
    assert text == "priors: expected at least one weight > 0 (a positive sum), got all 0"


def test_lpv_spec_rejects_wrong_lengths() -> None:
    text = _error_text(_lpv(means=[[0.1, 0.0, 0.0]]))
    assert text == "means: expected a 2×3 matrix (2 rows of 3 numbers), got 1 rows of lengths [3]"
    text = _error_text(_lpv(means=[[0.1, 0.0], [0.3, 0.0]]))
    assert text.startswith("means: expected a 2×3 matrix") and "lengths [2, 2]" in text
    text = _error_text(_lpv(covariances=[I3]))
    assert text == "covariances: expected K = 2 matrices of 3×3 (one per prior), got 1"
    text = _error_text(_lpv(A=[NEG_I3, [[-1.0, 0.0], [0.0, -1.0]]]))
    assert text.startswith("A.1: expected a 3×3 matrix (3 rows of 3 numbers), got 2 rows")


def test_lpv_spec_rejects_non_pd_covariance_and_names_the_component() -> None:
    bad = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -0.1]]
    text = _error_text(_lpv(covariances=[I3, bad]))
    assert text == (
        "covariances.1: expected a symmetric positive-definite covariance of component 1, "
        "got eigenvalues [-0.1, 1, 1]"
    )


def test_lpv_spec_rejects_non_hurwitz_component() -> None:
    unstable = [[0.2, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    text = _error_text(_lpv(A=[NEG_I3, unstable]))
    assert text == (
        "A.1: expected a Hurwitz matrix A_k of component 1 (every eigenvalue with real part < 0), "
        "got eigenvalues [0.2, -1, -1]"
    )


def test_lpv_spec_rejects_nan_covariance() -> None:
    cov = [[1.0, 0.0, 0.0], [0.0, float("nan"), 0.0], [0.0, 0.0, 1.0]]
    text = _error_text(_lpv(covariances=[I3, cov]))
    assert text == "covariances.1.1.1: input should be a finite number, got nan"


# ---------------------------------------------------------------------------------------------
# Public lpvDS files.


@needs_shared_data
@pytest.mark.parametrize("path", LPV_FILES, ids=lambda p: p.stem)
def test_public_lpvds_files_load(path: Path) -> None:
    raw = yaml.safe_load(path.read_text())
    spec = LPVDSSpec.from_lpvds_file(path)
    assert spec.n_components == int(raw["K"]) and spec.dim == int(raw["M"]) == 3
    assert math.isclose(sum(spec.priors), 1.0)
    assert spec.attractor == raw["attractor"]


@needs_shared_data
@pytest.mark.parametrize("path", LPV_FILES, ids=lambda p: p.stem)
def test_lpvds_means_are_stored_per_component(path: Path) -> None:
    """Mu[k·M:(k+1)·M] is mean k: those means lie near the demonstrations; a per-dimension
    reading (Mu as an M×K matrix) puts them more than a metre away."""
    raw = yaml.safe_load(path.read_text())
    k, m = int(raw["K"]), int(raw["M"])
    demo_points = np.vstack([np.reshape(raw["x0_all"], (-1, m)), raw["attractor"]])
    mu = np.asarray(raw["Mu"])

    def farthest_mean(means: np.ndarray) -> float:
        gaps = np.linalg.norm(means[:, None, :] - demo_points[None], axis=2)
        return float(gaps.min(axis=1).max())

    assert farthest_mean(np.asarray(LPVDSSpec.from_lpvds_file(path).means)) < 0.4
    assert farthest_mean(mu.reshape(m, k).T) > 1.0


def test_lpvds_layouts_on_a_hand_made_file(tmp_path: Path) -> None:
    """MATLAB writes A(:) (column-major); the Python port writes row-major."""
    a = [
        np.array([[-1.0, 2.0, 0.0], [0.0, -3.0, 4.0], [0.0, 0.0, -5.0]]),
        np.array([[-2.0, 0.0, 0.0], [1.0, -2.0, 0.0], [7.0, 0.5, -1.0]]),
    ]
    sigma = [
        np.diag([1.0, 2.0, 3.0]),
        np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 1.5]]),
    ]
    mu = [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]
    file = {
        "name": "hand-made",
        "K": 2.0,
        "M": 3.0,
        "Priors": [0.2, 0.6],
        "Mu": [v for row in mu for v in row],
        "Sigma": [float(v) for s in sigma for v in s.ravel(order="F")],
        "A": [float(v) for ak in a for v in ak.ravel(order="F")],
        "attractor": [0.0, 0.1, 0.2],
        "x0_all": [0.5, 0.5, 0.5],
        "dt": 0.01,
    }
    path = tmp_path / "hand.yml"
    path.write_text(yaml.safe_dump(file))
    col = LPVDSSpec.from_lpvds_file(path)
    row = LPVDSSpec.from_lpvds_file(path, layout="row_major")
    for k in range(2):
        np.testing.assert_array_equal(col.A[k], a[k])
        np.testing.assert_array_equal(row.A[k], a[k].T)
        np.testing.assert_array_equal(col.covariances[k], sigma[k])
        np.testing.assert_array_equal(row.covariances[k], sigma[k])
    assert col.means == mu
    assert col.priors == pytest.approx([0.25, 0.75])


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("K", 2.5, r"K: expected a positive whole number \(e.g. 9 or 9.0\), got 2.5"),
        ("M", "two", r"M: expected a positive whole number .*, got 'two'"),
        ("A", [0.0] * 5, r"A: expected a list of 4 numbers, got 5"),
        ("Mu", [0.1, float("inf")], r"Mu.1: expected a finite number, got inf"),
        ("Priors", None, r"Priors: required key is missing \(a list of 1 numbers\)"),
    ],
)
def test_lpvds_file_errors_name_the_key(
    tmp_path: Path, key: str, value: object, message: str
) -> None:
    file: dict[str, Any] = {
        "K": 1,
        "M": 2,
        "Priors": [1.0],
        "Mu": [0.1, 0.1],
        "Sigma": [1.0, 0.0, 0.0, 1.0],
        "A": [-1.0, 0.0, 0.0, -1.0],
        "attractor": [0.0, 0.0],
    }
    if value is None:
        del file[key]
    else:
        file[key] = value
    path = tmp_path / "bad.yml"
    path.write_text(yaml.safe_dump(file))
    with pytest.raises(DSFileError, match=message) as info:
        LPVDSSpec.from_lpvds_file(path)
    assert str(info.value).startswith(f"{path}: {key}")


def test_lpvds_file_nan_is_rejected(tmp_path: Path) -> None:
    text = "K: 1\nM: 1\nPriors: [1.0]\nMu: [.nan]\nSigma: [1.0]\nA: [-1.0]\nattractor: [0.0]\n"
    path = tmp_path / "nan.yml"
    path.write_text(text)
    with pytest.raises(DSFileError, match=r"Mu\.0: expected a finite number, got nan"):
        LPVDSSpec.from_lpvds_file(path)


def test_lpvds_file_with_unstable_component_names_file_and_field(tmp_path: Path) -> None:
    text = "K: 1\nM: 1\nPriors: [1.0]\nMu: [0.0]\nSigma: [1.0]\nA: [0.5]\nattractor: [0.0]\n"
    path = tmp_path / "unstable.yml"
    path.write_text(text)
    with pytest.raises(SpecError) as info:
        LPVDSSpec.from_lpvds_file(path)
    assert str(info.value) == (
        f"{path}: A.0: expected a Hurwitz matrix A_k of component 0 (every eigenvalue with real "
        "part < 0), got eigenvalues [0.5] (file key A)"
    )


# ---------------------------------------------------------------------------------------------
# SEDS: the file convention and validation.


@needs_shared_data
def test_seds_file_loads_in_the_attractor_frame() -> None:
    spec = SEDSSpec.from_seds_file(SEDS_FILE)
    assert spec.n_components == 3 and spec.dim == 3
    assert spec.attractor == [-0.6, -0.3, 0.15]
    sigma = np.asarray(spec.covariances)
    raw = np.asarray(yaml.safe_load(SEDS_FILE.read_text())["Sigma"]).reshape(3, 6, 6)
    np.testing.assert_array_equal(sigma[:, :3, :], raw[:, :3, :])
    np.testing.assert_array_equal(sigma[:, 3:, :3], raw[:, :3, 3:].transpose(0, 2, 1))


@needs_shared_data
def test_seds_file_convention_is_per_component_and_row_major() -> None:
    """Evidence: with Mu[k·dim:(k+1)·dim] = [μ_x; μ_ẋ] and Σ_ẋx = Sigma_k[:3, 3:]ᵀ (row-major
    block, rows 3..5 stored as zeros) every component satisfies SEDS's b_k = μ_ẋ − A_k μ_x = 0
    and A_k + A_kᵀ ≺ 0; reading Mu per dimension breaks b_k = 0 by tens of units."""
    raw = yaml.safe_load(SEDS_FILE.read_text())
    mu = np.asarray(raw["Mu"])
    sigma = np.asarray(raw["Sigma"]).reshape(3, 6, 6)
    assert not np.any(sigma[:, 3:, :])
    for layout, means in (("per_component", mu.reshape(3, 6)), ("per_dim", mu.reshape(6, 3).T)):
        residuals = []
        for k in range(3):
            a_k = sigma[k, :3, 3:].T @ np.linalg.inv(sigma[k, :3, :3])
            residuals.append(np.linalg.norm(means[k, 3:] - a_k @ means[k, :3]))
            assert np.max(np.linalg.eigvalsh(a_k + a_k.T)) < 0.0
        if layout == "per_component":
            assert max(residuals) < 1e-4
        else:
            assert min(residuals) > 10.0


@needs_shared_data
def test_seds_file_scales_multiply_mu_and_sigma() -> None:
    base = SEDSSpec.from_seds_file(SEDS_FILE)
    scaled = SEDSSpec.from_seds_file(SEDS_FILE, mu_scale=0.01, sigma_scale=1e-4)
    np.testing.assert_allclose(np.asarray(scaled.means), 0.01 * np.asarray(base.means))
    np.testing.assert_allclose(np.asarray(scaled.covariances), 1e-4 * np.asarray(base.covariances))


@needs_shared_data
def test_seds_file_rejects_a_moving_target(tmp_path: Path) -> None:
    raw = yaml.safe_load(SEDS_FILE.read_text())
    raw["attractor"] = [-0.6, -0.3, 0.15, 0.1, 0.0, 0.0]
    path = tmp_path / "moving.yml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(DSFileError, match=r"attractor: expected a zero target velocity"):
        SEDSSpec.from_seds_file(path)


def _seds_data(**overrides: Any) -> dict[str, Any]:
    spec = SEDSSpec.from_seds_file(SEDS_FILE)
    data = spec.model_dump(mode="json")
    data.update(overrides)
    return data


@needs_shared_data
def test_seds_spec_rejects_non_pd_position_block() -> None:
    data = _seds_data()
    data["covariances"][2][0][0] = -1.0
    text = _error_text(data)
    assert text.startswith(
        "covariances.2: expected a symmetric positive-definite position block Σ_xx = Σ[:M, :M] "
        "of component 2, got eigenvalues [-1.118"
    )


@needs_shared_data
def test_seds_spec_rejects_an_offset_equilibrium() -> None:
    data = _seds_data()
    data["means"][1][3] += 1.0
    text = _error_text(data)
    assert text.startswith("means.1: expected μ_ẋ,k = A_k μ_x,k (SEDS's b_k = 0")
    assert "got b_k = [1, " in text


@needs_shared_data
def test_seds_spec_rejects_asymmetric_cross_blocks() -> None:
    data = _seds_data()
    data["covariances"][0][3][0] += 1.0
    assert _error_text(data).startswith(
        "covariances.0: expected cross blocks Σ[M:, :M] = Σ[:M, M:]ᵀ"
    )


@needs_shared_data
def test_seds_spec_rejects_unstable_component() -> None:
    data = _seds_data()
    for row in range(3):
        for col in range(3):
            data["covariances"][0][3 + row][col] *= -1.0
            data["covariances"][0][col][3 + row] *= -1.0
    for d in range(3):
        data["means"][0][3 + d] *= -1.0
    assert _error_text(data).startswith(
        "covariances.0: expected A_k + A_kᵀ negative definite with A_k = Σ_ẋx Σ_xx⁻¹ "
        "(SEDS stability, component 0), got eigenvalues [0.1045, 0.4705, 0.8729]"
    )


@needs_shared_data
def test_seds_spec_requires_2m_columns() -> None:
    data = _seds_data(attractor=[0.0, 0.0])
    assert _error_text(data).startswith("means: expected a 3×4 matrix (3 rows of 4 numbers)")


# ---------------------------------------------------------------------------------------------
# Modulated DS validation.


def _modulated(*modulations: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": "modulated",
        "base": _linear(attractor=[0.0, 0.0, 0.0]),
        "modulations": list(modulations),
    }


ROTATION = {
    "type": "local_rotation",
    "center": [0.3, 0.0, 0.0],
    "radius": 0.1,
    "angle": 0.8,
    "axis": [0.0, 0.0, 2.0],
    "speed_scaling": 0.5,
}
OBSTACLE = {"type": "ellipsoid_obstacle", "center": [0.5, 0.0, 0.0], "semi_axes": [0.1, 0.2, 0.1]}


def test_modulated_spec_parses_nested_models() -> None:
    spec = load_ds_spec(_modulated(ROTATION, OBSTACLE))
    assert isinstance(spec, ModulatedDSSpec)
    assert isinstance(spec.modulations[0], LocalRotationSpec)
    assert isinstance(spec.modulations[1], EllipsoidObstacleSpec)
    assert spec.attractor == [0.0, 0.0, 0.0] and spec.dim == 3
    assert spec.modulations[1].rho == 1.0


def test_modulated_spec_rejects_attractor_inside_obstacle() -> None:
    text = _error_text(_modulated({**OBSTACLE, "center": [0.05, 0.0, 0.0]}))
    assert text == (
        "modulations.0: expected the attractor outside the ellipsoid obstacle (Γ(x*) > 1), "
        "got Γ(x*) = 0.5"
    )


def test_modulated_spec_rejects_attractor_inside_rotation_ball() -> None:
    text = _error_text(_modulated(OBSTACLE, {**ROTATION, "radius": 0.5}))
    assert text == (
        "modulations.1: expected the attractor outside the rotation's ball "
        "(‖x* − center‖ ≥ radius = 0.5 m), got ‖x* − center‖ = 0.3 m"
    )


def test_local_rotation_needs_a_3d_base() -> None:
    data = _modulated(ROTATION)
    data["base"] = {"type": "linear", "A": [[-1.0, 0.0], [0.0, -1.0]], "attractor": [0.0, 0.0]}
    text = _error_text(data)
    assert text == "modulations.0: expected a 3-D base DS for a local_rotation, got N = 2"


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("angle", 2.0, "expected |angle| < π/2 = 1.5708 rad"),
        ("speed_scaling", -1.0, "greater than or equal to -0.99"),
        ("radius", 0.0, "greater than 0"),
        ("axis", [0.0, 0.0, 0.0], "expected a non-zero 3-vector (the rotation axis)"),
        ("center", [0.0, 0.0], "at least 3 items"),
    ],
)
def test_local_rotation_field_limits(field: str, value: object, message: str) -> None:
    text = _error_text(_modulated({**ROTATION, field: value}))
    assert text.startswith(f"modulations.0.{field}: ") and message in text


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("rho", 0.5, "greater than or equal to 1"),
        ("semi_axes", [0.1, 0.0, 0.1], "greater than 0"),
        ("semi_axes", [0.1, 0.1], "expected 3 entries (one per entry of center), got 2"),
    ],
)
def test_obstacle_field_limits(field: str, value: object, message: str) -> None:
    text = _error_text(_modulated({**OBSTACLE, field: value}))
    assert text.startswith(f"modulations.0.{field}") and message in text


def test_obstacle_dimension_must_match_the_base() -> None:
    obstacle = {**OBSTACLE, "center": [0.5, 0.0], "semi_axes": [0.1, 0.1]}
    text = _error_text(_modulated(obstacle))
    assert text == "modulations.0.center: expected 3 entries (the DS dimension), got 2"


# ---------------------------------------------------------------------------------------------
# Round trips and loading.


@needs_shared_data
def test_every_spec_round_trips_through_json() -> None:
    specs = [
        load_ds_spec(_linear(potential={"type": "quadratic", "P": I3})),
        load_ds_spec(_lpv()),
        SEDSSpec.from_seds_file(SEDS_FILE),
        LPVDSSpec.from_lpvds_file(LPV_FILES[0]),
        load_ds_spec(_modulated(ROTATION, OBSTACLE)),
    ]
    for spec in specs:
        again = ds_spec_adapter.validate_json(spec.model_dump_json())
        assert again == spec


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".yml"])
def test_load_ds_spec_reads_files(tmp_path: Path, suffix: str) -> None:
    data = _modulated(ROTATION)
    path = tmp_path / f"task{suffix}"
    path.write_text(json.dumps(data) if suffix == ".json" else yaml.safe_dump(data))
    assert load_ds_spec(path) == load_ds_spec(data)
    assert load_ds_spec(str(path)) == load_ds_spec(data)


def test_load_ds_spec_rejects_other_suffixes(tmp_path: Path) -> None:
    path = tmp_path / "task.txt"
    path.write_text("{}")
    with pytest.raises(DSFileError, match=r"expected a .json, .yaml, .yml file, got suffix '.txt'"):
        load_ds_spec(path)


def test_load_ds_spec_file_errors_start_with_the_path(tmp_path: Path) -> None:
    path = tmp_path / "task.yaml"
    path.write_text(yaml.safe_dump(_linear(A=[[1.0]])))
    with pytest.raises(SpecError) as info:
        load_ds_spec(path)
    assert str(info.value) == f"{path}: attractor: expected 1 entries (one per row of A), got 3"
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(DSFileError, match=r"broken.json: not valid JSON"):
        load_ds_spec(broken)


@needs_shared_data
@pytest.mark.parametrize("scale", [0.0, -1.0, float("nan")])
def test_seds_file_scale_overrides_must_be_positive(scale: float) -> None:
    with pytest.raises(DSFileError, match="Mu_scale: expected a positive finite number"):
        SEDSSpec.from_seds_file(SEDS_FILE, mu_scale=scale)
