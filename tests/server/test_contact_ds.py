"""The contact task's pieces in the control core: the limit cycle, the DS carried onto a surface
(its split exact), the force term, and the task's validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pds.protocol.contact import ContactSpec
from pds.protocol.errors import SpecError
from pds.protocol.task import parse_task
from pds.server.control.curves import rk4_step
from pds.server.control.ds_contact import ContactDS, ContactForce, PlaneSurface
from pds.server.control.ds_limit_cycle import LimitCycleDS
from pds.server.control.ds_linear import LinearDS
from pds.server.control.dynamical_system import DynamicalSystem

SURFACE = PlaneSurface(np.array([0.6, 0.0, 0.22]), np.array([0.0, 0.3, 1.0]))


def _gradient(ds: DynamicalSystem, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    return np.array(
        [
            (ds.evaluate(x + h * e).potential - ds.evaluate(x - h * e).potential) / (2 * h)
            for e in np.eye(3)
        ]
    )


def _cycle() -> LimitCycleDS:
    return LimitCycleDS(np.array([0.6, 0.0, 0.22]), np.array([0.0, 0.3, 1.0]), 0.1, 0.1, 2.0, 3.0)


def _bases() -> list[DynamicalSystem]:
    a = np.array([[-2.0, 1.0, 0.0], [-1.0, -2.0, 0.0], [0.0, 0.5, -1.5]])
    attractor = np.array([0.65, 0.1, 0.22]) - SURFACE.distance(np.array([0.65, 0.1, 0.22])) * (
        SURFACE.normal
    )
    return [_cycle(), LinearDS(a, attractor)]


points = st.tuples(*(st.floats(-0.3, 0.3) for _ in range(3))).map(
    lambda p: np.array([0.6, 0.0, 0.22]) + np.array(p)
)


@settings(max_examples=60, deadline=None)
@given(points)
def test_the_limit_cycle_and_the_contact_ds_split_exactly(x: np.ndarray) -> None:
    """f_C = −∇V_C to finite-difference accuracy and f = f_C + f_R, for the limit cycle and for
    two DS carried onto a tilted plane."""
    for base in _bases():
        for ds in (base, ContactDS(base, SURFACE, 3.0)):
            value = ds.evaluate(x)
            np.testing.assert_allclose(value.f, value.f_c + value.f_r, atol=1e-12)
            np.testing.assert_allclose(value.f_c, -_gradient(ds, x), atol=1e-6)
            np.testing.assert_allclose(ds.velocity(x), value.f, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(points)
def test_the_limit_cycles_rotation_does_no_work_on_its_potential(x: np.ndarray) -> None:
    value = _cycle().evaluate(x)
    assert abs(float(value.f_r @ value.f_c)) <= 1e-12 * (1 + np.linalg.norm(value.f_r) ** 2)


def test_the_flow_reaches_the_circle_at_its_speed() -> None:
    ds = _cycle()
    x = np.array([0.75, 0.05, 0.30])
    for _ in range(3000):
        x = rk4_step(ds, x, 0.005)
    assert ds.distance_to_cycle(x) < 1e-6
    assert np.linalg.norm(ds.velocity(x)) == pytest.approx(0.1, rel=1e-5)


def test_the_contact_ds_brings_the_tool_onto_the_surface_and_moves_along_it() -> None:
    ds = ContactDS(_cycle(), SURFACE, 3.0)
    x = np.array([0.7, -0.05, 0.35])
    for _ in range(2000):
        x = rk4_step(ds, x, 0.005)
    assert abs(SURFACE.distance(x)) < 1e-9
    velocity = ds.velocity(x)
    assert abs(float(SURFACE.normal @ velocity)) < 1e-9
    assert np.linalg.norm(velocity) == pytest.approx(0.1, rel=1e-4)


def _contact(**overrides: object) -> ContactSpec:
    return ContactSpec.model_validate(
        {
            "surface": {"point_m": [0.6, 0.0, 0.22], "normal": [0, 0, 2.0]},
            "force_N": 10.0,
            **overrides,
        }
    )


def test_the_force_term_ramps_in_above_the_surface_and_presses_along_the_normal() -> None:
    term = ContactForce(_contact(activation_distance_m=0.01), 1e-3)
    above = term.force(np.array([0.6, 0.0, 0.22 + 0.011]))
    assert np.all(above == 0.0) and term.activation == 0.0
    half = term.force(np.array([0.6, 0.0, 0.225]))
    np.testing.assert_allclose(half, [0.0, 0.0, -5.0])
    for depth in (0.0, -0.005, -0.5):
        np.testing.assert_allclose(term.force(np.array([0.6, 0.0, 0.22 + depth])), [0, 0, -10.0])


def test_the_integral_corrects_the_measured_force_within_its_limit_and_forgets_off_contact() -> (
    None
):
    term = ContactForce(_contact(force_integral_gain_per_s=5.0, integral_limit_ratio=0.3), 1e-3)
    on = np.array([0.6, 0.0, 0.22])
    for _ in range(200):
        term.sense(np.array([0.0, 0.0, 8.0, 0.0, 0.0, 0.0]))  # 2 N short of F_d
        term.force(on)
    assert term.integral_N == pytest.approx(5.0 * 2.0 * 0.2)
    for _ in range(5000):
        term.sense(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
        term.force(on)
    assert term.integral_N == pytest.approx(3.0)  # 0.3 × F_d
    term.sense(None)  # a robot that cannot tell: the integral holds
    term.force(on)
    assert term.integral_N == pytest.approx(3.0)
    term.force(np.array([0.6, 0.0, 0.3]))
    assert term.integral_N == 0.0


def _task(**contact: object) -> dict[str, object]:
    return {
        "ds": {
            "type": "limit_cycle",
            "center": [0.6, 0.0, 0.22],
            "axis": [0, 0, 1],
            "radius_m": 0.1,
            "speed_m_per_s": 0.1,
        },
        "controller": {
            "type": "passive_ds",
            "lambdas_Ns_per_m": [100.0],
            "tank": {"capacity_J": 3, "initial_J": 2},
        },
        "contact": {
            "surface": {"point_m": [0.0, 0.0, 0.22], "normal": [0, 0, 1]},
            "force_N": 10.0,
            **contact,
        },
    }


def test_a_contact_task_loads() -> None:
    task = parse_task(_task())
    assert task.contact is not None and task.contact.force_N == 10.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"contact": {"surface": {"point_m": [0, 0, 0.2], "normal": [0, 0, 1]}, "force_N": 1}},
            "contact.surface: expected the DS's attractor on the surface (within 1 mm, world "
            "coordinates), got it 20 mm above it",
        ),
        (
            {"contact": {"surface": {"point_m": [0, 0, 0.22], "normal": [0, 0, 0]}, "force_N": 1}},
            "normal: expected a non-zero vector",
        ),
        (
            {
                "contact": {
                    "surface": {"point_m": [0, 0, 0.22], "normal": [0, 0, 1]},
                    "force_N": 101,
                }
            },
            "force_N",
        ),
        (
            {"controller": {"type": "passive_ds", "lambdas_Ns_per_m": [100.0]}},
            "controller.tank.initial_J: a contact task's tank must start below its top band, at "
            "most capacity_J − δ = 9 J",
        ),
        (
            {
                "controller": {
                    "type": "passive_ds",
                    "lambdas_Ns_per_m": [0.5],
                    "tank": {"initial_J": 5},
                }
            },
            "expected λ_1 ≥ 1 N·s/m, got 0.5",
        ),
    ],
)
def test_a_contact_task_that_cannot_work_is_refused_with_the_reason(
    change: dict[str, object], message: str
) -> None:
    with pytest.raises(SpecError, match=None) as caught:
        parse_task({**_task(), **change})
    assert message in str(caught.value)


def test_the_distance_to_the_goal_is_to_the_circle_and_the_surface() -> None:
    flat = PlaneSurface(np.array([0.6, 0.0, 0.22]), np.array([0.0, 0.0, 1.0]))
    cycle = LimitCycleDS(np.array([0.6, 0.0, 0.22]), np.array([0.0, 0.0, 1.0]), 0.1, 0.1, 2, 2)
    ds = ContactDS(cycle, flat, 3.0)
    assert ds.distance_to_goal(np.array([0.7, 0.0, 0.25])) == pytest.approx(0.03)
    assert ds.distance_to_goal(np.array([0.6, 0.0, 0.22])) == pytest.approx(0.1)
    assert cycle.distance_to_goal(np.array([0.6, 0.14, 0.22])) == pytest.approx(0.04)
