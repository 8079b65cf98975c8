"""The energy audit on randomized, seeded closed-loop runs of the 7-DoF MuJoCo arm.

Passive DS (controller A) must keep the passivity residual within tolerance for any DS, gains and
pushes; the same audit must catch the energy that a bypassed tank or the open-loop baseline
(controller B) generate.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from pds.server.control.robot_model import RobotModel
from tests.conftest import Simulate

NOMINAL_ATTRACTOR = np.array([0.55, 0.0, 0.35])


def _skew(u: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _random_linear_ds(rng: np.random.Generator, conservative: bool) -> dict[str, Any]:
    attractor = NOMINAL_ATTRACTOR + rng.uniform(-0.08, 0.08, size=3)
    if conservative:
        basis, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        a = -(basis * rng.uniform(1.2, 3.0, size=3)) @ basis.T
    else:
        a = -rng.uniform(1.5, 2.5) * np.eye(3) + rng.uniform(1.5, 2.5) * _skew(_unit(rng))
    return {"type": "linear", "A": a.tolist(), "attractor": attractor.tolist()}


def _random_lpv_ds(rng: np.random.Generator, start: np.ndarray, conservative: bool) -> dict:
    attractor = NOMINAL_ATTRACTOR + rng.uniform(-0.05, 0.05, size=3)
    k = 3
    means = [attractor + (start - attractor) * (i + 0.5) / k for i in range(k)]
    covariances = []
    matrices = []
    for _ in range(k):
        basis, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        covariances.append(((basis * rng.uniform(0.002, 0.01, size=3)) @ basis.T).tolist())
        symmetric = -(basis * rng.uniform(1.2, 3.0, size=3)) @ basis.T
        rotation = 0.0 if conservative else rng.uniform(1.5, 2.5)
        matrices.append((symmetric + rotation * _skew(_unit(rng))).tolist())
    return {
        "type": "lpv",
        "priors": rng.dirichlet(np.ones(k)).tolist(),
        "means": [m.tolist() for m in means],
        "covariances": covariances,
        "A": matrices,
        "attractor": attractor.tolist(),
        "potential": {"type": "quadratic", "P": (1.0 * np.eye(3)).tolist()},
    }


def _random_controller(rng: np.random.Generator) -> dict[str, Any]:
    capacity = float(rng.uniform(2.0, 20.0))
    orthogonal = rng.uniform(60.0, 300.0, size=2)
    if rng.uniform() < 0.5:
        orthogonal[:] = orthogonal[0]
    return {
        "type": "passive_ds",
        "lambdas_Ns_per_m": [float(rng.uniform(20.0, 40.0)), *orthogonal.tolist()],
        "tank": {"capacity_J": capacity, "initial_J": float(rng.uniform(0.0, capacity))},
    }


def _random_pushes(rng: np.random.Generator) -> list[dict[str, Any]]:
    """One to three pushes, all over by 3 s."""
    pushes: list[dict[str, Any]] = []
    for _ in range(int(rng.integers(1, 4))):
        kind = rng.choice(["step", "impulse", "random"])
        start = float(rng.uniform(0.2, 1.5))
        if kind == "step":
            force = (rng.uniform(5.0, 20.0) * _unit(rng)).tolist()
            end = start + float(rng.uniform(0.2, 1.5))
            pushes.append({"type": "step", "start_s": start, "end_s": end, "force": force})
        elif kind == "impulse":
            force = (rng.uniform(10.0, 40.0) * _unit(rng)).tolist()
            pushes.append({"type": "impulse", "start_s": start, "duration_s": 0.05, "force": force})
        else:
            pushes.append(
                {
                    "type": "random",
                    "start_s": start,
                    "end_s": start + 1.5,
                    "seed": int(rng.integers(0, 2**31)),
                    "max_force": float(rng.uniform(5.0, 20.0)),
                    "bandwidth_hz": 2.0,
                }
            )
    return pushes


def _assert_passive(summary: dict[str, Any], capacity_J: float) -> None:
    assert summary["max_passivity_residual_J"] <= summary["passivity_tolerance_J"], summary
    assert summary["passive"] is True
    assert 0.0 <= summary["tank_min_J"] <= summary["tank_max_J"] <= capacity_J


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("conservative", [True, False], ids=["conservative", "rotational"])
def test_linear_ds_runs_stay_passive_and_converge(
    simulate: Simulate, seed: int, conservative: bool
) -> None:
    rng = np.random.default_rng(1000 * seed + conservative)
    ds = _random_linear_ds(rng, conservative)
    start = np.asarray(ds["attractor"]) + rng.uniform(0.12, 0.2) * _unit(rng)
    controller = _random_controller(rng)
    task = {"ds": ds, "controller": controller, "start": {"position_m": start.tolist()}}
    result = simulate(task, _random_pushes(rng), seconds=10.0)
    _assert_passive(result.summary, controller["tank"]["capacity_J"])
    assert result.summary["final_position_error_m"] < 5e-3, result.summary


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("conservative", [True, False], ids=["symmetric", "rotational"])
def test_lpv_ds_runs_stay_passive_and_converge(
    simulate: Simulate, seed: int, conservative: bool
) -> None:
    rng = np.random.default_rng(2000 * seed + conservative)
    start = NOMINAL_ATTRACTOR + np.array([0.0, 0.2, 0.15]) + rng.uniform(-0.03, 0.03, size=3)
    ds = _random_lpv_ds(rng, start, conservative)
    controller = _random_controller(rng)
    task = {"ds": ds, "controller": controller, "start": {"position_m": start.tolist()}}
    result = simulate(task, _random_pushes(rng), seconds=10.0)
    _assert_passive(result.summary, controller["tank"]["capacity_J"])
    assert result.summary["final_position_error_m"] < 5e-3, result.summary


def test_empty_tank_without_conservative_part_stands_still(simulate: Simulate) -> None:
    """f_C ≡ 0 and s = 0: every DS force would need energy the tank lacks, so nothing moves."""
    ds = {
        "type": "linear",
        "A": [[-1.0, -4.0, 0.0], [4.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        "attractor": NOMINAL_ATTRACTOR.tolist(),
        "potential": {"type": "none"},
    }
    start = NOMINAL_ATTRACTOR + np.array([0.0, 0.15, 0.1])
    task = {
        "ds": ds,
        "controller": {"type": "passive_ds", "tank": {"capacity_J": 5.0, "initial_J": 0.0}},
        "start": {"position_m": start.tolist()},
    }
    result = simulate(task, seconds=5.0)
    path = result.log.data["ee_position"]
    assert np.linalg.norm(path - path[0], axis=1).max() < 1e-3
    _assert_passive(result.summary, 5.0)


def _circling_hand(center: np.ndarray, axis: np.ndarray, radius: float, turns: int) -> dict:
    """A hand spring whose hand point circles `center` about `axis` once every 2 s."""
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    times = np.linspace(0.0, 2.0 * turns, 80 * turns + 1)
    points = [center + radius * (np.cos(np.pi * t) * u + np.sin(np.pi * t) * v) for t in times]
    return {
        "type": "hand_spring",
        "start_s": 0.0,
        "end_s": 2.0 * turns,
        "stiffness": 300.0,
        "damping": 0.0,
        "max_force": 60.0,
        "waypoints": [
            {"t_s": float(t), "position": p.tolist()} for t, p in zip(times, points, strict=True)
        ],
    }


def _rotational_task(bypass: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    axis = np.array([1.0, 0.0, 0.0])
    ds = {
        "type": "linear",
        "A": (-0.3 * np.eye(3) + 6.0 * _skew(axis)).tolist(),
        "attractor": NOMINAL_ATTRACTOR.tolist(),
    }
    hand = _circling_hand(NOMINAL_ATTRACTOR, axis, radius=0.1, turns=3)
    start = hand["waypoints"][0]["position"]
    task = {
        "ds": ds,
        "controller": {
            "type": "passive_ds",
            "bypass_tank": bypass,
            "tank": {"capacity_J": 2.0, "initial_J": 2.0},
        },
        "start": {"position_m": start},
    }
    return task, hand


def test_bypassed_tank_is_caught_by_the_audit(simulate: Simulate) -> None:
    """A rotational field pumps energy into a hand that keeps the arm circling; with the tank
    bypassed nothing stops it, and the audit shows the energy generated."""
    task, hand = _rotational_task(bypass=True)
    summary = simulate(task, [hand], seconds=6.0).summary
    assert summary["passive"] is False
    assert summary["max_passivity_residual_J"] > 20 * summary["passivity_tolerance_J"]
    assert summary["energy_generated_J"] > 1.0


def test_same_scenario_with_the_tank_stays_passive(simulate: Simulate) -> None:
    task, hand = _rotational_task(bypass=False)
    summary = simulate(task, [hand], seconds=6.0).summary
    _assert_passive(summary, 2.0)


def test_baseline_held_back_while_its_reference_runs_is_caught_by_the_audit(
    simulate: Simulate,
) -> None:
    """Controller B: a stiff hand holds the arm at its start for 3 s while the open-loop reference
    runs to the attractor; its spring and feed-forward generate energy."""
    start = NOMINAL_ATTRACTOR + np.array([0.0, 0.2, 0.15])
    task = {
        "ds": {
            "type": "linear",
            "A": (-1.5 * np.eye(3)).tolist(),
            "attractor": NOMINAL_ATTRACTOR.tolist(),
        },
        "controller": {"type": "baseline_impedance", "stiffness_N_per_m": 100.0},
        "start": {"position_m": start.tolist()},
    }
    hold = {
        "type": "hand_spring",
        "start_s": 0.0,
        "end_s": 3.0,
        "stiffness": 2000.0,
        "damping": 50.0,
        "max_force": 100.0,
        "hand_start": start.tolist(),
    }
    summary = simulate(task, [hold], seconds=5.0).summary
    assert summary["passive"] is False
    assert summary["max_passivity_residual_J"] > 1.0
    assert summary["energy_generated_J"] > 1.0


def test_audit_storage_matches_an_independent_recomputation(
    simulate: Simulate, robot: RobotModel
) -> None:
    """The logged storage equals ½q̇ᵀMq̇ + λ_1 V_C(x) + s recomputed from the logged state, and
    the supplied energy equals Σ τ_extᵀΔq: the audit does not just echo the controller."""
    a = -1.5 * np.eye(3) + 2.0 * _skew(np.array([1.0, 0.0, 0.0]))
    lambda_1 = 25.0
    task = {
        "ds": {"type": "linear", "A": a.tolist(), "attractor": NOMINAL_ATTRACTOR.tolist()},
        "controller": {"type": "passive_ds", "lambdas_Ns_per_m": [lambda_1, 150.0, 150.0]},
        "start": {"position_m": (NOMINAL_ATTRACTOR + np.array([0.0, 0.2, 0.15])).tolist()},
    }
    push = {"type": "step", "start_s": 0.5, "end_s": 1.5, "force": [5.0, 10.0, 0.0]}
    data = simulate(task, [push], seconds=3.0).log.data
    symmetric = 0.5 * (a + a.T)
    for k in range(0, 3000, 97):
        q, dq = data["q"][k], data["dq"][k]
        kinetic = 0.5 * dq @ robot.compute(q, dq).mass_matrix @ dq
        e = robot.forward_position(q) - NOMINAL_ATTRACTOR
        potential = lambda_1 * (-0.5 * e @ symmetric @ e)
        assert data["storage"][k] == pytest.approx(kinetic + potential + data["tank"][k], abs=1e-9)
    work = np.einsum("ij,ij->i", data["tau_ext"][:-1], np.diff(data["q"], axis=0))
    np.testing.assert_allclose(data["supplied"][1:], np.cumsum(work), atol=1e-9)
    assert np.abs(data["supplied"]).max() > 0.1
