"""Model sanity: a well-scaled DS gets no warning; one saved in mm, or with a component that is
far too fast, gets warnings that name the component and the figure."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pds.protocol.ds import LPVDSSpec, SEDSSpec
from pds.protocol.task import TaskSpec, load_task
from pds.server.control.ds_sanity import sanity_warnings
from tests.conftest import REPO_ROOT, SHARED_DATA, needs_shared_data

EXAMPLE_TASKS = sorted((REPO_ROOT / "examples" / "tasks").glob("*.yaml"))
TURN_TO_FRONT = {"quaternion_wxyz": [0.0, 0.0, 0.0, 1.0]}  # 180° about z, as users place them
NEG_I3 = [[-1.5, 0.0, 0.0], [0.0, -1.5, 0.0], [0.0, 0.0, -1.5]]
ATTRACTOR = [0.55, 0.0, 0.35]


def _task(ds: dict[str, Any], **fields: Any) -> TaskSpec:
    return TaskSpec.model_validate({"ds": ds, **fields})


def _in_mm(ds: dict[str, Any]) -> dict[str, Any]:
    """`ds` as if saved in mm: positions (and, for SEDS, velocities) ×1000, covariances ×1e6.

    For a linear DS and an LPV-DS, A [1/s] does not change; nor does SEDS's A_k = Σ_ẋx Σ_xx⁻¹.
    """
    scaled = dict(ds, attractor=[1000.0 * v for v in ds["attractor"]])
    if ds["type"] in ("lpv", "seds"):
        scaled["means"] = (1000.0 * np.asarray(ds["means"])).tolist()
        scaled["covariances"] = (1e6 * np.asarray(ds["covariances"])).tolist()
    return scaled


def _seds(gains: list[float], offsets: list[list[float]], sigma_m: float = 0.05) -> dict:
    """A SEDS whose component k is A_k = gains[k]·I, centred offsets[k] [m] from x*."""
    covariances, means = [], []
    for gain, offset in zip(gains, offsets, strict=True):
        block = np.zeros((6, 6))
        block[:3, :3] = sigma_m**2 * np.eye(3)
        block[3:, :3] = block[:3, 3:] = gain * sigma_m**2 * np.eye(3)  # Σ_ẋx = A_k Σ_xx
        block[3:, 3:] = np.eye(3)
        covariances.append(block.tolist())
        means.append(list(offset) + [gain * v for v in offset])  # μ_ẋ = A_k μ_x: b_k = 0
    priors = [1.0 / len(gains)] * len(gains)
    return {
        "type": "seds",
        "priors": priors,
        "means": means,
        "covariances": covariances,
        "attractor": ATTRACTOR,
    }


def _lpv(matrices: list[list[list[float]]], priors: list[float] | None = None) -> dict:
    """An LPV-DS whose Gaussians sit 0.1 m apart along y from 0.1 m above the attractor."""
    k = len(matrices)
    return {
        "type": "lpv",
        "priors": priors if priors is not None else [1.0] * k,
        "means": [[0.55, 0.1 * i, 0.45] for i in range(k)],
        "covariances": [(0.003 * np.eye(3)).tolist()] * k,
        "A": matrices,
        "attractor": ATTRACTOR,
    }


SEDS_3 = _seds([-1.5, -2.0, -1.0], [[0.0, 0.2, 0.1], [0.0, 0.1, 0.05], [0.1, 0.0, 0.0]])


@pytest.mark.parametrize("path", EXAMPLE_TASKS, ids=lambda p: p.stem)
def test_the_example_tasks_get_no_warning(path: Path) -> None:
    assert sanity_warnings(load_task(path)) == []


def test_a_well_scaled_seds_gets_no_warning() -> None:
    assert sanity_warnings(_task(SEDS_3)) == []


def test_a_linear_ds_saved_in_mm_is_named_by_its_attractor_alone() -> None:
    """A is unchanged by the scaling, so only the attractor, 652 m away, gives it away."""
    ds = {"type": "linear", "A": NEG_I3, "attractor": ATTRACTOR}
    assert sanity_warnings(_task(_in_mm(ds))) == [
        "attractor 652 m from the robot base (at [550, 0, 350] m, world): farther than 3 m, out "
        "of reach of a 1 m arm; was the model saved in mm or cm?"
    ]


def test_an_lpv_ds_saved_in_mm_names_each_components_mean_and_speed() -> None:
    ds = load_task(REPO_ROOT / "examples" / "tasks" / "lpv_two_phase.yaml").ds.model_dump()
    found = sanity_warnings(_task(_in_mm(ds)))
    assert found[0].startswith("attractor 652 m from the robot base")
    assert found[1].startswith("LPV-DS component 0: mean 770 m from the robot base")
    assert found[3].startswith("LPV-DS component 1: mean 670 m from the robot base")
    # The data move 1000× faster: ‖A_0 e‖ at 2σ = 0.126 m past component 0's mean, 0.36 m from
    # x*, is 0.9 m/s in metres, 898 "m/s" in mm.
    assert found[2].startswith("LPV-DS component 0: speed ‖A_0 (x − x*)‖ = 898 m/s at 2σ from")
    assert found[4].startswith("LPV-DS component 1: speed ‖A_1 (x − x*)‖ = 325 m/s at 2σ from")
    assert len(found) == 5, found


def test_a_seds_saved_in_mm_names_each_component() -> None:
    found = sanity_warnings(_task(_in_mm(SEDS_3)))
    assert found[0].startswith("attractor 652 m from the robot base")
    for k in range(3):
        assert any(w.startswith(f"SEDS component {k}: mean ") for w in found), found
        assert any(w.startswith(f"SEDS component {k}: speed ") for w in found), found
    assert len(found) == 7, "A_k [1/s] does not change with the units: no eigenvalue warning"


def test_a_seds_component_with_eigenvalue_minus_8500_is_named_with_its_time_constant() -> None:
    ds = _seds([-1.5, -8.5e3, -1.0], [[0.0, 0.2, 0.1], [0.0, 0.1, 0.05], [0.1, 0.0, 0.0]])
    found = sanity_warnings(_task(ds))
    assert (
        "SEDS component 1: eigenvalue -8.5e3 1/s of A_1 (time constant 0.118 ms): faster than "
        "100 1/s, implausible for a 1 m arm; was the model saved in mm or cm?"
    ) in found
    # Over its data (0.2 m from x*, 2σ past its mean) and 1 m from x*, where it dominates:
    assert found[1].startswith("SEDS component 1: speed ‖A_1 (x − x*)‖ = 1.75e3 m/s at 2σ from")
    assert found[2].startswith("SEDS: speed 8.5e3 m/s 1 m from the attractor (")
    assert "where component 1 dominates" in found[2]
    assert len(found) == 3, found


def test_an_lpv_component_with_eigenvalue_minus_8500_is_named() -> None:
    fast = (-8.5e3 * np.eye(3)).tolist()
    found = sanity_warnings(_task(_lpv([NEG_I3, NEG_I3, fast])))
    assert found[0] == (
        "LPV-DS component 2: eigenvalue -8.5e3 1/s of A_2 (time constant 0.118 ms): faster than "
        "100 1/s, implausible for a 1 m arm; was the model saved in mm or cm?"
    )
    assert found[1].startswith("LPV-DS component 2: speed ‖A_2 (x − x*)‖ = 2.77e3 m/s at 2σ from")
    assert "where component 2 dominates" in found[2] and len(found) == 3, found


def test_a_fast_rotation_is_named_by_its_modulus() -> None:
    spin = [[-1.0, -200.0, 0.0], [200.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    found = sanity_warnings(_task({"type": "linear", "A": spin, "attractor": ATTRACTOR}))
    assert found[0] == (
        "linear DS: eigenvalue -1+200j 1/s of A (|λ| = 200 1/s, time scale 5 ms): faster than "
        "100 1/s, implausible for a 1 m arm; was the model saved in mm or cm?"
    )
    assert found[1].startswith("linear DS: speed 200 m/s 1 m from the attractor (")


def test_a_component_with_prior_zero_is_skipped_and_indices_stay_the_specs() -> None:
    fast = (-500.0 * np.eye(3)).tolist()
    assert sanity_warnings(_task(_lpv([fast, NEG_I3], priors=[0.0, 1.0]))) == []
    found = sanity_warnings(_task(_lpv([fast, NEG_I3, fast], priors=[0.0, 1.0, 1.0])))
    assert [w.split(":")[0] for w in found] == [
        "LPV-DS component 2",
        "LPV-DS component 2",
        "LPV-DS",
    ], found
    assert "component 2 dominates" in found[2]


def test_an_lpv_mixture_unstable_at_its_attractor_is_named() -> None:
    """Each A_k is Hurwitz (eigenvalues −1), so the loader accepts it; their mean at x* has
    eigenvalue +4."""
    shear = [[-1.0, 10.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    sheared = np.array(shear).T.tolist()
    ds = _lpv([shear, sheared]) | {"means": [ATTRACTOR, ATTRACTOR]}
    assert sanity_warnings(_task(ds)) == [
        "LPV-DS: the attractor is unstable: J = Σ_k γ_k(x*) A_k at x* has eigenvalue 4 1/s "
        "(real part ≥ 0): every A_k is Hurwitz, their mixture at x* is not (no common Lyapunov "
        "function)"
    ]


def test_a_modulated_ds_names_its_base() -> None:
    fast = (-300.0 * np.eye(3)).tolist()
    ds = {
        "type": "modulated",
        "base": {"type": "linear", "A": fast, "attractor": ATTRACTOR},
        "modulations": [
            {"type": "ellipsoid_obstacle", "center": [0.55, 0.1, 0.4], "semi_axes": [0.05] * 3}
        ],
    }
    found = sanity_warnings(_task(ds))
    assert found[0].startswith("base linear DS: eigenvalue -300 1/s of A (time constant 3.33 ms)")
    assert found[1].startswith("modulated DS: speed ")


def test_an_obstacle_that_makes_the_attractor_unstable_is_named() -> None:
    """A sheared but Hurwitz base; an obstacle 1 cm from x* squeezes the flow across its normal
    n ∝ (−1, 1, 0), and M(x*) A has an eigenvalue +2."""
    base = {"type": "linear", "A": [[-1.0, 5.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]}
    obstacle = {
        "type": "ellipsoid_obstacle",
        "center": [0.5076, 0.0424, 0.35],
        "semi_axes": [0.05] * 3,
    }
    ds = {"type": "modulated", "base": base | {"attractor": ATTRACTOR}, "modulations": [obstacle]}
    assert sanity_warnings(_task(ds)) == [
        "modulated DS: the attractor is unstable: the Jacobian of the modulated field at x* has "
        "eigenvalue 2.02 1/s (real part ≥ 0): an obstacle near x* can do this to a stable base "
        "(M(x*) A is not Hurwitz)"
    ]


def test_the_distance_from_the_base_is_taken_in_the_world() -> None:
    ds = {"type": "linear", "A": NEG_I3, "attractor": [0.5, 0.0, 0.0]}
    placed = _task(ds, ds_frame={"position_m": [3.0, 0.0, 0.0], **TURN_TO_FRONT})
    assert sanity_warnings(placed) == []  # turned back to 2.5 m
    far = _task(ds, ds_frame={"position_m": [3.0, 0.0, 0.0]})
    assert sanity_warnings(far) == [
        "attractor 3.5 m from the robot base (at [3.5, 0, 0] m, world): farther than 3 m, out of "
        "reach of a 1 m arm; was the model saved in mm or cm?"
    ]


def test_the_module_loads_without_pinocchio() -> None:
    """`pds task submit` runs the checks on a base install, which has no pinocchio."""
    probe = (
        "import sys, pds.server.control.ds_sanity; "
        "sys.exit('pinocchio' in sys.modules or 'mujoco' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", probe], check=False, timeout=60).returncode == 0


# -- the published models (../shared) ---------------------------------------------------------


@needs_shared_data
@pytest.mark.parametrize("name", ["CShape-top-pqlf", "sink-pqlf"])
@pytest.mark.parametrize("frame", [None, TURN_TO_FRONT], ids=["as_published", "turned"])
def test_the_published_lpv_models_get_no_warning(name: str, frame: dict | None) -> None:
    spec = LPVDSSpec.from_lpvds_file(SHARED_DATA / "lpvDS" / f"{name}.yml")
    assert sanity_warnings(_task(spec.model_dump(), ds_frame=frame)) == []


@needs_shared_data
def test_the_published_lpv_model_saved_in_mm_names_all_nine_components() -> None:
    spec = LPVDSSpec.from_lpvds_file(SHARED_DATA / "lpvDS" / "CShape-top-pqlf.yml")
    found = sanity_warnings(_task(_in_mm(spec.model_dump())))
    assert found[0].startswith("attractor 777 m from the robot base")
    for k in range(9):
        assert any(w.startswith(f"LPV-DS component {k}: mean ") for w in found), found


@needs_shared_data
def test_the_published_seds_model_warns_of_its_gmm_tens_of_metres_away() -> None:
    """Curve_go_left's GMM, read in metres as the file gives no scale, lies 36–51 m from the
    base and moves at up to 43 m/s there; its A_k (|λ| ≤ 0.40 1/s) are plausible."""
    spec = SEDSSpec.from_seds_file(SHARED_DATA / "seDS" / "Curve_go_left.yml")
    found = sanity_warnings(_task(spec.model_dump(), ds_frame=TURN_TO_FRONT))
    assert [w.split(": ")[1].split(" ")[0] for w in found] == ["mean", "speed"] * 3, found
    assert found[0] == (
        "SEDS component 0: mean 37.4 m from the robot base (at [-35.2, 6.12, -11.3] m, world): "
        "farther than 3 m, out of reach of a 1 m arm; was the model saved in mm or cm?"
    )
    assert found[2].startswith("SEDS component 1: mean 51.5 m from the robot base")
    assert found[5].startswith("SEDS component 2: speed ‖A_2 (x − x*)‖ = 42.9 m/s at 2σ from")


@needs_shared_data
def test_the_published_seds_model_read_as_cm_gets_no_warning() -> None:
    """With Mu ×0.01 and Sigma ×1e-4 (cm → m) its means lie 0.36–0.51 m from the attractor."""
    path = SHARED_DATA / "seDS" / "Curve_go_left.yml"
    spec = SEDSSpec.from_seds_file(path, mu_scale=0.01, sigma_scale=1e-4)
    assert sanity_warnings(_task(spec.model_dump(), ds_frame=TURN_TO_FRONT)) == []


def test_a_task_whose_evaluator_refuses_it_gets_a_warning_not_an_error() -> None:
    """The attractor on a rotation ball's surface: ‖x* − c‖ = radius by `math.dist`, the spec's
    check, is a rounding below it by `np.linalg.norm`, the evaluator's."""
    attractor = [0.21327155153435973, 0.4589931219679968, 0.08724998293084574]
    center = [0.8701448475755365, 0.6317071082430643, -0.9945229996597038]
    rotation = {"type": "local_rotation", "center": center, "angle": 0.5, "axis": [0, 0, 1]}
    ds = {
        "type": "modulated",
        "base": {"type": "linear", "A": NEG_I3, "attractor": attractor},
        "modulations": [rotation | {"radius": math.dist(attractor, center)}],
    }
    (found,) = sanity_warnings(_task(ds))
    assert found.startswith(
        "modulated DS: not checked, the controller's evaluator refuses it: rotations.0: expected "
        "the attractor outside the rotation ball"
    )
