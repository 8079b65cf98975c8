"""A DS, and a task, can be only as large as a DS in pds can be: 3-D, 64 Gaussian components,
16 modulations (4 modulated DS deep), 16 joints. The bounds are the schema's own (so OpenAPI
shows them), refuse before any linear algebra, and say what is accepted."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from pds.protocol.ds import (
    MAX_COMPONENTS,
    MAX_DS_DIMENSION,
    MAX_MODULATED_NESTING,
    MAX_MODULATIONS,
    ds_spec_adapter,
)
from pds.protocol.task import MAX_JOINTS, TaskSpec

LINEAR = {"type": "linear", "A": (-np.eye(3)).tolist(), "attractor": [0.5, 0.0, 0.3]}
OBSTACLE = {"type": "ellipsoid_obstacle", "center": [0.2, 0.3, 0.3], "semi_axes": [0.05] * 3}


def _lpv(components: int) -> dict[str, Any]:
    rng = np.random.default_rng(components)
    return {
        "type": "lpv",
        "priors": [1.0 / components] * components,
        "means": rng.normal(scale=0.1, size=(components, 3)).tolist(),
        "covariances": [(0.01 * np.eye(3)).tolist()] * components,
        "A": [(-np.eye(3)).tolist()] * components,
        "attractor": [0.5, 0.0, 0.3],
    }


def _first_error(data: dict[str, Any]) -> tuple[str, tuple[str | int, ...], str]:
    with pytest.raises(ValidationError) as raised:
        ds_spec_adapter.validate_python(data)
    error = raised.value.errors()[0]
    return error["type"], error["loc"], error["msg"]


def test_the_largest_mixture_the_kernel_evaluates_is_accepted_one_more_is_not() -> None:
    assert ds_spec_adapter.validate_python(_lpv(MAX_COMPONENTS)).n_components == 64
    kind, where, message = _first_error(_lpv(MAX_COMPONENTS + 1))
    assert (kind, where[-1]) == ("too_long", "priors")
    assert message == "List should have at most 64 items after validation, not 65"


def test_a_matrix_larger_than_the_ds_space_is_refused_by_its_rows_before_any_check() -> None:
    n = 1000
    kind, where, message = _first_error(
        {"type": "linear", "A": (-np.eye(n)).tolist(), "attractor": [0.0] * n}
    )
    assert (kind, where) == ("too_long", ("linear", "A"))
    assert message == f"List should have at most {MAX_DS_DIMENSION} items after validation, not {n}"
    row = copy.deepcopy(LINEAR)
    row["A"][0] = [-1.0, 0.0, 0.0, 0.0]
    assert _first_error(row)[:2] == ("too_long", ("linear", "A", 0))


def test_a_seds_model_lives_in_twice_the_ds_space() -> None:
    means = [[0.0] * 7]
    kind, where, _message = _first_error(
        {
            "type": "seds",
            "priors": [1.0],
            "means": means,
            "covariances": [[[1.0]]],
            "attractor": [0.0],
        }
    )
    assert (kind, where) == ("too_long", ("seds", "means", 0))


def test_modulations_are_bounded_in_all_and_in_depth() -> None:
    many = {"type": "modulated", "base": LINEAR, "modulations": [OBSTACLE] * (MAX_MODULATIONS + 1)}
    assert _first_error(many)[:2] == ("too_long", ("modulated", "modulations"))

    half = [OBSTACLE] * (MAX_MODULATIONS // 2 + 1)
    inner = {"type": "modulated", "base": LINEAR, "modulations": half}
    kind, _where, message = _first_error({"type": "modulated", "base": inner, "modulations": half})
    assert kind == "value_error"
    assert f"modulations: expected at most {MAX_MODULATIONS} modulations in all" in message
    assert "got 18" in message

    nested: dict[str, Any] = LINEAR
    for _ in range(MAX_MODULATED_NESTING + 1):
        nested = {"type": "modulated", "base": nested}
    message = _first_error(nested)[2]
    assert (
        f"base: expected at most {MAX_MODULATED_NESTING} modulated DS inside one another" in message
    )


def test_a_task_has_as_many_gains_as_directions_and_at_most_16_joints() -> None:
    controller = {"type": "passive_ds", "lambdas_Ns_per_m": [1.0] * 4}
    task: dict[str, Any] = {"ds": LINEAR, "controller": controller}
    with pytest.raises(ValidationError, match="at most 3 items"):
        TaskSpec.model_validate(task)
    for where, values in (
        ("start", {"q_rad": [0.0] * (MAX_JOINTS + 1)}),
        ("posture", {"target_q_rad": [0.0] * (MAX_JOINTS + 1)}),
        ("limits", {"joint_torque_Nm": [1.0] * (MAX_JOINTS + 1)}),
    ):
        with pytest.raises(ValidationError, match="at most 16 items"):
            TaskSpec.model_validate({"ds": LINEAR, where: values})
    assert TaskSpec.model_validate({"ds": LINEAR, "start": {"q_rad": [0.0] * 7}})


def test_the_bounds_are_in_the_json_schema() -> None:
    schema = TaskSpec.model_json_schema()
    lpv = schema["$defs"]["LPVDSSpec"]["properties"]
    assert lpv["priors"]["maxItems"] == MAX_COMPONENTS
    assert lpv["A"]["maxItems"] == MAX_COMPONENTS
    assert lpv["A"]["items"]["maxItems"] == MAX_DS_DIMENSION
    assert schema["$defs"]["ModulatedDSSpec"]["properties"]["modulations"]["maxItems"] == 16
    seds = schema["$defs"]["SEDSSpec"]["properties"]
    assert seds["covariances"]["items"]["items"]["maxItems"] == 2 * MAX_DS_DIMENSION
