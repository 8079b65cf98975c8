"""Perturbation file schema: valid documents, example files, and one-line error messages."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator, model_validator

from pds.protocol.errors import SpecError, format_validation_error
from pds.protocol.perturbation import (
    PROFILE_TYPES,
    HandSpringSpec,
    ImpulseSpec,
    PerturbationFile,
    RampSpec,
    RandomSpec,
    StepSpec,
    load_perturbation_file,
    parse_perturbation,
)

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "perturbations"

STEP: dict[str, Any] = {"type": "step", "start_s": 1.0, "end_s": 2.5, "force": [0, 15, 0]}
IMPULSE: dict[str, Any] = {
    "type": "impulse",
    "start_s": 1.0,
    "duration_s": 0.05,
    "force": [1, 0, 0],
}
RAMP: dict[str, Any] = {
    "type": "ramp",
    "start_s": 1.0,
    "rise_s": 0.5,
    "hold_s": 1.0,
    "fall_s": 0.5,
    "force": [0, 0, -10],
}
HAND: dict[str, Any] = {
    "type": "hand_spring",
    "start_s": 1.0,
    "end_s": 4.0,
    "stiffness": 200.0,
    "damping": 10.0,
    "hand_start": [0.5, 0.0, 0.5],
    "hand_velocity": [0.0, 0.05, 0.0],
    "max_force": 25.0,
}
RANDOM: dict[str, Any] = {
    "type": "random",
    "start_s": 0.5,
    "end_s": 3.5,
    "seed": 7,
    "max_force": 20.0,
    "bandwidth_hz": 2.0,
}


def _doc(*profiles: dict[str, Any], **extra: Any) -> dict[str, Any]:
    """A perturbation document with these profiles."""
    return {"version": 1, "profiles": list(profiles), **extra}


def _with(base: dict[str, Any], **changes: Any) -> dict[str, Any]:
    """A copy of a profile with some keys replaced (None removes the key)."""
    out = {**base, **changes}
    return {k: v for k, v in out.items() if v is not None}


# ---------------------------------------------------------------------------------------------
# Valid documents.


def test_each_profile_type_parses_to_its_model() -> None:
    spec = parse_perturbation(_doc(IMPULSE, STEP, RAMP, HAND, RANDOM))
    kinds = [type(p) for p in spec.profiles]
    assert kinds == [ImpulseSpec, StepSpec, RampSpec, HandSpringSpec, RandomSpec]
    assert [p.type for p in spec.profiles] == list(PROFILE_TYPES)
    step = spec.profiles[1]
    assert isinstance(step, StepSpec)
    assert step.force == (0.0, 15.0, 0.0)
    assert spec.max_force_n == 100.0


def test_defaults() -> None:
    impulse = parse_perturbation(_doc(IMPULSE)).profiles[0]
    assert isinstance(impulse, ImpulseSpec)
    assert impulse.shape == "half_sine"
    rnd = parse_perturbation(_doc(RANDOM)).profiles[0]
    assert isinstance(rnd, RandomSpec)
    assert rnd.fade_s == 0.25
    hand = parse_perturbation(_doc(_with(HAND, hand_velocity=None))).profiles[0]
    assert isinstance(hand, HandSpringSpec)
    assert hand.hand_velocity is None


def test_empty_profile_list_means_no_perturbation() -> None:
    spec = parse_perturbation({"profiles": []})
    assert spec.profiles == []
    assert spec.end_time_s == 0.0
    assert parse_perturbation({}) == spec


def test_windows_and_end_time() -> None:
    spec = parse_perturbation(_doc(IMPULSE, STEP, RAMP, HAND, RANDOM))
    windows = [p.window_s for p in spec.profiles]
    assert windows == [(1.0, 1.05), (1.0, 2.5), (1.0, 3.0), (1.0, 4.0), (0.5, 3.5)]
    assert spec.end_time_s == 4.0


def test_waypoints_trajectory_parses() -> None:
    hand = _with(
        HAND,
        hand_start=None,
        hand_velocity=None,
        waypoints=[{"t_s": 1.0, "position": [0, 0, 0]}, {"t_s": 2.0, "position": [0, 0.1, 0]}],
    )
    spec = parse_perturbation(_doc(hand)).profiles[0]
    assert isinstance(spec, HandSpringSpec)
    assert spec.waypoints is not None
    assert spec.waypoints[1].position == (0.0, 0.1, 0.0)


def test_models_are_frozen_and_round_trip() -> None:
    spec = parse_perturbation(_doc(IMPULSE, STEP, RAMP, HAND, RANDOM))
    with pytest.raises(ValidationError):
        spec.max_force_n = 5.0  # type: ignore[misc]
    again = parse_perturbation(json.loads(spec.model_dump_json()))
    assert again == spec


def test_all_example_files_load() -> None:
    names = {p.name for p in EXAMPLES.glob("*.yaml")}
    expected = {
        "none.yaml",
        "push_then_release.yaml",
        "impulse.yaml",
        "ramp.yaml",
        "hand_spring.yaml",
        "random.yaml",
    }
    assert expected <= names
    for name in sorted(names):
        spec = load_perturbation_file(EXAMPLES / name)
        assert isinstance(spec, PerturbationFile)
    assert load_perturbation_file(EXAMPLES / "none.yaml").profiles == []
    push = load_perturbation_file(EXAMPLES / "push_then_release.yaml").profiles
    assert push == [StepSpec(type="step", start_s=1.0, end_s=2.5, force=(0.0, 15.0, 0.0))]
    rnd = load_perturbation_file(EXAMPLES / "random.yaml").profiles[0]
    assert isinstance(rnd, RandomSpec)
    assert (rnd.seed, rnd.max_force, rnd.bandwidth_hz, rnd.window_s) == (7, 20.0, 2.0, (0.5, 3.5))
    hand = load_perturbation_file(EXAMPLES / "hand_spring.yaml").profiles[0]
    assert isinstance(hand, HandSpringSpec)
    assert (hand.stiffness, hand.end_s) == (1000.0, 3.0)


def test_json_file_loads(tmp_path: Path) -> None:
    path = tmp_path / "p.json"
    path.write_text(json.dumps(_doc(STEP)))
    assert load_perturbation_file(path).profiles[0] == parse_perturbation(_doc(STEP)).profiles[0]


# ---------------------------------------------------------------------------------------------
# Invalid documents: one line naming the field and what is accepted.

INVALID: list[tuple[str, dict[str, Any], str]] = [
    (
        "wrong vector length",
        _doc(_with(STEP, force=[0, 15])),
        "profiles.0.force: expected 3 finite numbers [N], got 2",
    ),
    (
        "negative duration",
        _doc(_with(IMPULSE, duration_s=-0.05)),
        "profiles.0.duration_s: expected a finite number > 0 [s], got -0.05",
    ),
    (
        "zero duration",
        _doc(_with(IMPULSE, duration_s=0)),
        "profiles.0.duration_s: expected a finite number > 0 [s], got 0",
    ),
    (
        "end before start",
        _doc(_with(STEP, start_s=2.0, end_s=1.5)),
        "profiles.0.end_s: expected a time after start_s = 2 [s], got 1.5",
    ),
    (
        "end equal to start",
        _doc(_with(RANDOM, end_s=0.5)),
        "profiles.0.end_s: expected a time after start_s = 0.5 [s], got 0.5",
    ),
    (
        "nan scalar",
        _doc(_with(STEP, start_s=float("nan"))),
        "profiles.0.start_s: expected a finite number ≥ 0 [s], got nan",
    ),
    (
        "nan in a vector",
        _doc(STEP, _with(IMPULSE, force=[0, float("nan"), 0])),
        "profiles.1.force: expected 3 finite numbers [N], got nan at index 1",
    ),
    (
        "inf in a vector",
        _doc(_with(HAND, hand_start=[0, 0, float("inf")])),
        "profiles.0.hand_start: expected 3 finite numbers [m], got inf at index 2",
    ),
    (
        "unknown type",
        _doc(_with(STEP, type="kick")),
        "profiles.0.type: expected one of impulse, step, ramp, hand_spring, random, got 'kick'",
    ),
    (
        "missing type",
        _doc(_with(STEP, type=None)),
        "profiles.0.type: required field is missing; "
        "expected one of impulse, step, ramp, hand_spring, random",
    ),
    (
        "profile not a mapping",
        _doc(5),  # type: ignore[arg-type]
        "profiles.0: expected a mapping with a 'type' field, got 5",
    ),
    (
        "negative stiffness",
        _doc(_with(HAND, stiffness=-200)),
        "profiles.0.stiffness: expected a finite number ≥ 0 [N/m], got -200",
    ),
    (
        "negative damping",
        _doc(_with(HAND, damping=-1.5)),
        "profiles.0.damping: expected a finite number ≥ 0 [N s/m], got -1.5",
    ),
    (
        "zero max force",
        _doc(_with(RANDOM, max_force=0)),
        "profiles.0.max_force: expected a finite number > 0 [N], got 0",
    ),
    (
        "fractional seed",
        _doc(_with(RANDOM, seed=1.5)),
        "profiles.0.seed: expected an integer ≥ 0, got 1.5",
    ),
    (
        "bool as a number",
        _doc(_with(STEP, start_s=True)),
        "profiles.0.start_s: expected a finite number ≥ 0 [s], got True",
    ),
    (
        "string as a number",
        _doc(_with(RAMP, rise_s="0.5")),
        "profiles.0.rise_s: expected a finite number ≥ 0 [s], got '0.5'",
    ),
    (
        "zero-length ramp",
        _doc(_with(RAMP, rise_s=0, hold_s=0, fall_s=0)),
        "profiles.0: expected rise_s + hold_s + fall_s > 0 [s], got 0",
    ),
    (
        "missing field",
        _doc(_with(STEP, force=None)),
        "profiles.0.force: required field is missing",
    ),
    (
        "misspelt field",
        _doc(_with(STEP, forse=[0, 1, 0])),
        "profiles.0.forse: unknown field (did you mean 'force'? extra fields are not accepted)",
    ),
    (
        "both hand trajectories",
        _doc(_with(HAND, waypoints=[{"t_s": 1.0, "position": [0, 0, 0]}])),
        "profiles.0: expected either hand_start (+ hand_velocity) or waypoints, got both",
    ),
    (
        "no hand trajectory",
        _doc(_with(HAND, hand_start=None, hand_velocity=None)),
        "profiles.0: expected hand_start [m] (+ optional hand_velocity [m/s]) or waypoints, "
        "got neither",
    ),
    (
        "waypoint times not increasing",
        _doc(
            _with(
                HAND,
                hand_start=None,
                hand_velocity=None,
                waypoints=[
                    {"t_s": 1.0, "position": [0, 0, 0]},
                    {"t_s": 1.0, "position": [0, 0, 1]},
                ],
            )
        ),
        "profiles.0.waypoints: expected strictly increasing t_s [s], got waypoints.1.t_s = 1 "
        "after waypoints.0.t_s = 1",
    ),
    (
        "bad waypoint position",
        _doc(
            _with(
                HAND,
                hand_start=None,
                hand_velocity=None,
                waypoints=[{"t_s": 1.0, "position": [0, 0]}],
            )
        ),
        "profiles.0.waypoints.0.position: expected 3 finite numbers [m], got 2",
    ),
    ("wrong version", {"version": 2, "profiles": []}, "version: expected 1, got 2"),
    (
        "bad global clip",
        {"profiles": [], "max_force_n": -1},
        "max_force_n: expected a finite number > 0 [N], got -1",
    ),
    (
        "profiles not a list",
        {"profiles": "step"},
        "profiles: input should be a valid list, got 'step'",
    ),
    (
        "several errors",
        _doc(_with(STEP, start_s=-1, force=[1])),
        "profiles.0.start_s: expected a finite number ≥ 0 [s], got -1 (and 1 more error)",
    ),
]


@pytest.mark.parametrize(
    ("document", "message"), [case[1:] for case in INVALID], ids=[case[0] for case in INVALID]
)
def test_invalid_document_gives_one_line_naming_the_field(
    document: dict[str, Any], message: str
) -> None:
    with pytest.raises(SpecError) as info:
        parse_perturbation(document)
    assert str(info.value) == message
    assert "\n" not in str(info.value)
    assert isinstance(info.value.__cause__, ValidationError)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "profiles:\n  - {type: step, start_s: 1, end_s: 2, force: [0, 1]}\n",
            "profiles.0.force: expected 3 finite numbers [N], got 2",
        ),
        (
            "profiles:\n  - {type: step, start_s: .nan, end_s: 2, force: [0, 1, 0]}\n",
            "profiles.0.start_s: expected a finite number ≥ 0 [s], got nan",
        ),
        (
            "profiles:\n  - {type: wobble}\n",
            "profiles.0.type: expected one of impulse, step, ramp, hand_spring, random, "
            "got 'wobble'",
        ),
        ("", "file is empty; write `profiles: []` for no perturbation"),
        ("- 1\n- 2\n", "(top level): expected a mapping of field names to values, got [1, 2]"),
    ],
)
def test_invalid_yaml_file_message_starts_with_the_path(
    tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(SpecError) as info:
        load_perturbation_file(path)
    assert str(info.value) == f"{path}: {message}"
    assert info.value.detail == message
    assert info.value.source == str(path)


def test_unreadable_and_unparsable_files(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match=r"cannot read file"):
        load_perturbation_file(tmp_path / "missing.yaml")
    wrong_suffix = tmp_path / "p.txt"
    wrong_suffix.write_text("profiles: []")
    with pytest.raises(SpecError, match=r"expected a \.yaml, \.yml or \.json file, got suffix"):
        load_perturbation_file(wrong_suffix)
    broken = tmp_path / "broken.yaml"
    broken.write_text("profiles: [\n")
    with pytest.raises(
        SpecError, match=r"^.*broken\.yaml: not valid YAML: line 2, column 1: "
    ) as info:
        load_perturbation_file(broken)
    assert "\n" not in str(info.value)
    broken_json = tmp_path / "broken.json"
    broken_json.write_text("{")
    with pytest.raises(SpecError, match=r"not valid JSON"):
        load_perturbation_file(broken_json)


# ---------------------------------------------------------------------------------------------
# format_validation_error as a general utility.


class _Plain(BaseModel):
    """A model raising plain ValueErrors that name their field, as other spec files do."""

    model_config = ConfigDict(extra="forbid")
    gain: float
    limits: tuple[float, float] = (0.0, 1.0)

    @field_validator("gain")
    @classmethod
    def _positive(cls, value: float) -> float:
        if value <= 0:
            raise ValueError("gain: must be > 0 [N/m]")
        return value

    @model_validator(mode="after")
    def _ordered(self) -> _Plain:
        if self.limits[0] > self.limits[1]:
            raise ValueError("limits.1: must be ≥ limits.0")
        return self


def test_formatter_strips_value_error_prefix_and_keeps_builtin_messages() -> None:
    with pytest.raises(ValidationError) as info:
        _Plain.model_validate({"gain": -1})
    assert format_validation_error(info.value) == "gain: must be > 0 [N/m], got -1"
    with pytest.raises(ValidationError) as info:
        _Plain.model_validate({"gain": 1, "limits": [2, 1]})
    assert format_validation_error(info.value) == "limits.1: must be ≥ limits.0"


class _Refined(BaseModel):
    """A field validator whose message names a sub-field of its field."""

    limits: tuple[float, float]

    @field_validator("limits")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if value[0] > value[1]:
            raise ValueError("limits.1: must be ≥ limits.0")
        return value


class _Outer(BaseModel):
    """Nests `_Refined` one level down."""

    inner: _Refined


def test_formatter_merges_a_field_named_in_the_message_with_the_location() -> None:
    with pytest.raises(ValidationError) as info:
        _Outer.model_validate({"inner": {"limits": [2, 1]}})
    assert format_validation_error(info.value) == "inner.limits.1: must be ≥ limits.0"
    with pytest.raises(ValidationError) as info:
        _Plain.model_validate({"gain": "x"})
    assert format_validation_error(info.value) == (
        "gain: input should be a valid number, unable to parse string as a number, got 'x'"
    )


def test_formatter_without_the_document_keeps_union_tags() -> None:
    document = _doc(_with(STEP, force=[1]))
    with pytest.raises(ValidationError) as info:
        PerturbationFile.model_validate(document)
    assert format_validation_error(info.value).startswith("profiles.0.step.force: ")
    assert format_validation_error(info.value, document).startswith("profiles.0.force: ")
