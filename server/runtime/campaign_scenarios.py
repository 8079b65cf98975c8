"""Seeded randomized scenarios for the passivity campaign (`pds sweep`).

A scenario is plain data (JSON-able, picklable): a task document, a perturbation document, the
task changes asked for mid-run and the run's length. Scenario i of seed S is drawn from its own
generator, `default_rng([S, i])`, so any one of them can be rerun alone (`pds sweep --only i`)
and a campaign of 1000 begins with the same 100 as a campaign of 100.

What is drawn:

- the DS: random linear (conservative, or rotational with |skew| ≈ |sym|), random LPV-DS (2 to 4
  components), a modulated DS around an obstacle on the way, and the public LPV-DS and SEDS
  models of `../shared/data/public-ds-models/` placed as docs/task-files.md shows, from their
  demonstrations' starts, and DSs learned from demonstrations by pds itself (LPV-DS, SEDS and
  LMDS on LASA shapes, `examples/learned/`: `pds learn`'s tasks, lifted into the arm's yz
  plane), from near their first demonstration's start;
- the gains λ_1..λ_3 (equal or distinct orthogonal eigenvalues), the tank's size and initial
  level, sometimes a gain schedule (in time or distance), an orientation spring or a posture
  spring;
- 0 to 3 pushes: steps, half-sine impulses, band-limited random forces, and a hand spring that
  holds the arm for a while;
- sometimes a gain change (which carries the motion) or a switch to another DS, mid-run.

Negative controls, which must be flagged: the baseline (controller B) held by a hand while its
open-loop reference runs on, and a tank-bypassed controller whose rotational field pumps energy
into a hand that keeps it circling.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

NOMINAL_ATTRACTOR = np.array([0.55, 0.0, 0.35])
"""Where the random DS's attractors lie, in front of the arm [m]."""

PASSIVE_DS = "passive_ds"
BASELINE = "baseline"
BYPASSED = "bypassed_tank"
NEGATIVE_CONTROLS = (BASELINE, BYPASSED)
"""Controllers that are expected to fail the verdict: a campaign flags them or fails."""

_NEGATIVE_SHARE = 0.08
"""Share of the scenarios that are negative controls (half of each kind)."""
_PUBLIC_SHARE = 0.25
"""Share of the passive-DS scenarios on a public model (when the models are there)."""
_LEARNED_SHARE = 0.15
"""Share of the passive-DS scenarios on a learned model (when those are given). Drawn from a
generator of its own, so that the other scenarios are what they were without them."""

# ds_frame of the public models: LASA's setup lies behind this arm's base; turned 180° about z.
_TURNED = {"position_m": [0.0, 0.0, 0.0], "quaternion_wxyz": [0.0, 0.0, 0.0, 1.0]}
_TURN = np.array([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Scenario:
    """One campaign run, as data.

    Attributes:
        index: Its number in the campaign.
        seed: The campaign's seed (the scenario's generator is `default_rng([seed, index])`).
        family: The DS family ("linear_conservative", "linear_rotational", "lpv", "modulated",
            "public:<file>" or "learned:<file>").
        controller: PASSIVE_DS, BASELINE or BYPASSED.
        task: The task document (its `ds` may name a public model's file, by absolute path).
        perturbation: The perturbation document.
        changes: (time [s], task document) of each change asked for mid-run.
        seconds: Simulated time [s].
    """

    index: int
    seed: int
    family: str
    controller: str
    task: dict[str, Any]
    perturbation: dict[str, Any]
    changes: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    seconds: float = 6.0

    @property
    def negative_control(self) -> bool:
        """Whether the verdict must flag this run."""
        return self.controller in NEGATIVE_CONTROLS

    def as_json(self) -> dict[str, Any]:
        """The scenario as a JSON document (each change as [time, task])."""
        document = asdict(self)
        document["changes"] = [[at, task] for at, task in self.changes]
        return document


def _unit(rng: np.random.Generator) -> np.ndarray:
    vector = rng.normal(size=3)
    return vector / np.linalg.norm(vector)


def _skew(u: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


def _floats(values: np.ndarray) -> list[Any]:
    rounded: list[Any] = np.round(values, 6).tolist()
    return rounded


def _linear_ds(rng: np.random.Generator, conservative: bool) -> dict[str, Any]:
    attractor = NOMINAL_ATTRACTOR + rng.uniform(-0.08, 0.08, size=3)
    if conservative:
        basis, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        a = -(basis * rng.uniform(0.8, 3.0, size=3)) @ basis.T
    else:
        a = -rng.uniform(1.0, 2.5) * np.eye(3) + rng.uniform(1.0, 2.5) * _skew(_unit(rng))
    return {"type": "linear", "A": _floats(a), "attractor": _floats(attractor)}


def _lpv_ds(rng: np.random.Generator, start: np.ndarray) -> dict[str, Any]:
    attractor = NOMINAL_ATTRACTOR + rng.uniform(-0.05, 0.05, size=3)
    k = int(rng.integers(2, 5))
    rotational = rng.uniform() < 0.5
    means, covariances, matrices = [], [], []
    for i in range(k):
        means.append(attractor + (start - attractor) * (i + 0.5) / k)
        basis, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        covariances.append(_floats((basis * rng.uniform(0.002, 0.01, size=3)) @ basis.T))
        symmetric = -(basis * rng.uniform(1.0, 3.0, size=3)) @ basis.T
        rotation = rng.uniform(1.0, 2.5) if rotational else 0.0
        matrices.append(_floats(symmetric + rotation * _skew(_unit(rng))))
    return {
        "type": "lpv",
        "priors": _floats(rng.dirichlet(np.ones(k))),
        "means": [_floats(m) for m in means],
        "covariances": covariances,
        "A": matrices,
        "attractor": _floats(attractor),
        "potential": {"type": "quadratic", "P": np.eye(3).tolist()},
    }


def _modulated_ds(rng: np.random.Generator, start: np.ndarray) -> dict[str, Any]:
    """A conservative linear DS around an ellipsoid on the way from `start`: the obstacle is
    small against its distance to the attractor and to the start, so both lie well outside it
    (an obstacle next to the attractor can make it unstable)."""
    base = _linear_ds(rng, conservative=True)
    attractor = np.asarray(base["attractor"])
    fraction = rng.uniform(0.4, 0.6)
    center = attractor + (start - attractor) * fraction
    reach = fraction * float(np.linalg.norm(start - attractor))
    return {
        "type": "modulated",
        "base": base,
        "modulations": [
            {
                "type": "ellipsoid_obstacle",
                "center": _floats(center + rng.normal(0.0, 0.05 * reach, 3)),
                "semi_axes": _floats(rng.uniform(0.15, 0.3, size=3) * reach),
                "rho": float(np.round(rng.uniform(1.0, 2.0), 3)),
            }
        ],
    }


def _public_models(folder: Path | None) -> list[tuple[str, dict[str, Any], np.ndarray]]:
    """(name, ds reference, candidate starts in the world) of each public model found (a copy:
    the scenario may change it)."""
    if folder is None or not folder.is_dir():
        return []
    return copy.deepcopy(_read_public_models(folder))


@functools.cache
def _read_public_models(folder: Path) -> list[tuple[str, dict[str, Any], np.ndarray]]:
    """`_public_models`, read once per process: a campaign draws thousands of scenarios."""
    models = []
    for path in sorted((folder / "lpvDS").glob("*.yml")):
        raw = yaml.safe_load(path.read_text())
        starts = np.asarray(raw.get("x0_all", []), dtype=float)
        if starts.ndim == 1:
            starts = starts.reshape(3, -1, order="F")  # MATLAB's column-major 3×N
        reference: dict[str, Any] = {
            "file": str(path),
            "format": "lpvds",
            "layout": "column_major",
        }
        models.append((path.name, reference, (starts.T * _TURN)))
    for path in sorted((folder / "seDS").glob("*.yml")):
        raw = yaml.safe_load(path.read_text())
        attractor = np.asarray(raw["attractor"][:3], dtype=float) * _TURN
        # As docs/task-files.md places Curve_go_left: 0.15 m aside and 0.1 m above the target.
        starts = attractor + np.array([[0.0, 0.15, 0.1], [0.0, -0.15, 0.1], [0.1, 0.1, 0.1]])
        reference = {"file": str(path), "format": "seds", "potential": {"type": "auto"}}
        models.append((path.name, reference, starts))
    return models


def _learned_models(folder: Path | None) -> list[tuple[str, dict[str, Any]]]:
    """(name, task document) of each learned task (`*.yaml`) in `folder` (a copy)."""
    if folder is None or not folder.is_dir():
        return []
    return copy.deepcopy(_read_learned_models(folder))


@functools.cache
def _read_learned_models(folder: Path) -> list[tuple[str, dict[str, Any]]]:
    return [(path.name, yaml.safe_load(path.read_text())) for path in sorted(folder.glob("*.yaml"))]


def _learned_scenario(
    rng: np.random.Generator,
    index: int,
    seed: int,
    models: list[tuple[str, dict[str, Any]]],
    seconds: float,
) -> Scenario:
    """A learned task from near its first demonstration's start, with a drawn controller and
    pushes (no mid-run changes: the task is the model as learned)."""
    name, learned = models[int(rng.integers(len(models)))]
    start = np.asarray(learned["start"]["position_m"], dtype=float) + rng.normal(0.0, 0.01, 3)
    task: dict[str, Any] = {
        "name": f"scenario_{index}",
        "ds": learned["ds"],
        "start": {"position_m": _floats(start)},
        "controller": _controller(rng),
    }
    _extras(rng, task)
    perturbation = {"profiles": _pushes(rng, start, until_s=0.6 * seconds)}
    return Scenario(index, seed, f"learned:{name}", PASSIVE_DS, task, perturbation, [], seconds)


def _controller(rng: np.random.Generator) -> dict[str, Any]:
    capacity = float(np.round(rng.uniform(0.5, 20.0), 3))
    orthogonal = rng.uniform(60.0, 300.0, size=2)
    if rng.uniform() < 0.5:
        orthogonal[:] = orthogonal[0]
    lambda_1 = float(rng.uniform(10.0, 60.0))
    spec: dict[str, Any] = {
        "type": "passive_ds",
        "lambdas_Ns_per_m": _floats(np.array([lambda_1, *orthogonal])),
        "tank": {"capacity_J": capacity, "initial_J": float(np.round(rng.uniform(0, capacity), 3))},
    }
    if rng.uniform() < 0.25:
        variable = "time" if rng.uniform() < 0.5 else "distance"
        at = [0.0, 1.5, 3.0] if variable == "time" else [0.0, 0.05, 0.15]
        points = [
            {"at": a, "lambdas_Ns_per_m": _floats(rng.uniform([5, 60, 60], [120, 300, 300]))}
            for a in at
        ]
        spec["schedule"] = {"variable": variable, "points": points}
    return spec


def _pushes(rng: np.random.Generator, start: np.ndarray, until_s: float) -> list[dict[str, Any]]:
    """0 to 3 pushes, all over by `until_s`."""
    pushes: list[dict[str, Any]] = []
    for _ in range(int(rng.integers(0, 4))):
        kind = rng.choice(["step", "impulse", "random", "hand_spring"])
        begin = float(np.round(rng.uniform(0.1, until_s - 1.0), 3))
        if kind == "step":
            end = min(begin + float(rng.uniform(0.2, 1.5)), until_s)
            force = _floats(rng.uniform(5.0, 25.0) * _unit(rng))
            pushes.append({"type": "step", "start_s": begin, "end_s": end, "force": force})
        elif kind == "impulse":
            force = _floats(rng.uniform(10.0, 50.0) * _unit(rng))
            pushes.append({"type": "impulse", "start_s": begin, "duration_s": 0.05, "force": force})
        elif kind == "random":
            pushes.append(
                {
                    "type": "random",
                    "start_s": begin,
                    "end_s": min(begin + 1.5, until_s),
                    "seed": int(rng.integers(0, 2**31)),
                    "max_force": float(np.round(rng.uniform(5.0, 25.0), 3)),
                    "bandwidth_hz": 2.0,
                }
            )
        else:  # a hand grasps near the start point and drags the arm slowly, then lets go
            pushes.append(
                {
                    "type": "hand_spring",
                    "start_s": begin,
                    "end_s": min(begin + float(rng.uniform(0.5, 2.0)), until_s),
                    "stiffness": float(np.round(rng.uniform(200.0, 1500.0), 1)),
                    "damping": float(np.round(rng.uniform(5.0, 40.0), 1)),
                    "hand_start": _floats(start + rng.normal(0.0, 0.03, 3)),
                    "hand_velocity": _floats(rng.normal(0.0, 0.05, 3)),
                    "max_force": 60.0,
                }
            )
    return pushes


def _extras(rng: np.random.Generator, task: dict[str, Any]) -> None:
    """Sometimes an orientation or a posture spring."""
    if rng.uniform() < 0.3:
        task["orientation"] = {"stiffness_Nm_per_rad": float(np.round(rng.uniform(2, 20), 2))}
    if rng.uniform() < 0.2:
        task["posture"] = {"stiffness_Nm_per_rad": float(np.round(rng.uniform(0.5, 5), 2))}


def _changes(
    rng: np.random.Generator, task: dict[str, Any], start: np.ndarray, seconds: float
) -> list[tuple[float, dict[str, Any]]]:
    """Sometimes a gain change, sometimes a switch to another DS, mid-run."""
    changes: list[tuple[float, dict[str, Any]]] = []
    draw = rng.uniform()
    at = float(np.round(rng.uniform(0.8, 0.5 * seconds), 3))
    if draw < 0.2:
        gains = {**task, "controller": {**task["controller"]}}
        gains["controller"].pop("schedule", None)
        gains["controller"]["lambdas_Ns_per_m"] = _floats(
            rng.uniform([10.0, 60.0, 60.0], [80.0, 300.0, 300.0])
        )
        changes.append((at, gains))
    elif draw < 0.35:
        other = {**task, "name": f"{task['name']}_switched", "ds": _linear_ds(rng, False)}
        changes.append((at, other))
    return changes


def _negative_control(
    rng: np.random.Generator, index: int, seed: int, kind: str, seconds: float
) -> Scenario:
    if kind == BASELINE:
        # A stiff hand holds the arm at its start while the open-loop reference runs to the
        # attractor: the impedance spring winds up with energy no port supplied.
        ds = _linear_ds(rng, conservative=True)
        start = np.asarray(ds["attractor"]) + rng.uniform(0.15, 0.25) * _unit(rng)
        task = {
            "name": f"negative_baseline_{index}",
            "ds": ds,
            "controller": {
                "type": "baseline_impedance",
                "stiffness_N_per_m": float(np.round(rng.uniform(100.0, 300.0), 1)),
            },
            "start": {"position_m": _floats(start)},
        }
        hold = {
            "type": "hand_spring",
            "start_s": 0.0,
            "end_s": float(np.round(rng.uniform(2.0, 3.0), 3)),
            "stiffness": 2000.0,
            "damping": 50.0,
            "max_force": 100.0,
            "hand_start": _floats(start),
        }
        perturbation = {"profiles": [hold]}
        return Scenario(
            index, seed, "linear_conservative", BASELINE, task, perturbation, [], seconds
        )
    # A rotational field with the tank bypassed pushes the arm ahead of a hand that drags it
    # around the attractor: f_R does positive work that the hand absorbs, which nothing stops.
    axis = _unit(rng)
    attractor = NOMINAL_ATTRACTOR + rng.uniform(-0.03, 0.03, size=3)
    ds = {
        "type": "linear",
        "A": _floats(-0.3 * np.eye(3) + rng.uniform(5.0, 7.0) * _skew(axis)),
        "attractor": _floats(attractor),
    }
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    radius = float(rng.uniform(0.08, 0.12))
    turns = 3
    times = np.linspace(0.0, 2.0 * turns, 80 * turns + 1)
    points = [attractor + radius * (np.cos(np.pi * t) * u + np.sin(np.pi * t) * v) for t in times]
    hand = {
        "type": "hand_spring",
        "start_s": 0.0,
        "end_s": 2.0 * turns,
        "stiffness": 300.0,
        "damping": 0.0,
        "max_force": 60.0,
        "waypoints": [
            {"t_s": float(t), "position": _floats(p)} for t, p in zip(times, points, strict=True)
        ],
    }
    task = {
        "name": f"negative_bypassed_{index}",
        "ds": ds,
        "controller": {
            "type": "passive_ds",
            "bypass_tank": True,
            "tank": {"capacity_J": 2.0, "initial_J": 2.0},
        },
        "start": {"position_m": _floats(points[0])},
    }
    return Scenario(
        index, seed, "linear_rotational", BYPASSED, task, {"profiles": [hand]}, [], seconds
    )


def scenario(
    index: int,
    seed: int,
    public_models: Path | None,
    seconds: float = 6.0,
    learned_models: Path | None = None,
) -> Scenario:
    """Scenario `index` of the campaign of `seed` (public models from `public_models`, learned
    tasks from `learned_models`, where those folders exist)."""
    rng = np.random.default_rng([seed, index])
    draw = rng.uniform()
    if draw < _NEGATIVE_SHARE:
        kind = BASELINE if draw < _NEGATIVE_SHARE / 2 else BYPASSED
        return _negative_control(rng, index, seed, kind, seconds)
    learned = _learned_models(learned_models)
    side = np.random.default_rng([seed, index, 1])
    if learned and side.uniform() < _LEARNED_SHARE:
        return _learned_scenario(side, index, seed, learned, seconds)
    models = _public_models(public_models)
    families = ["linear_conservative", "linear_rotational", "lpv", "modulated"]
    if models and rng.uniform() < _PUBLIC_SHARE:
        family = f"public:{models[int(rng.integers(len(models)))][0]}"
    else:
        family = families[int(rng.integers(len(families)))]
    start = NOMINAL_ATTRACTOR + rng.uniform(0.12, 0.22) * _unit(rng)
    task: dict[str, Any] = {"name": f"scenario_{index}"}
    if family.startswith("public:"):
        _, reference, starts = next(m for m in models if f"public:{m[0]}" == family)
        start = starts[int(rng.integers(len(starts)))] + rng.normal(0.0, 0.01, 3)
        task["ds"] = reference
        task["ds_frame"] = _TURNED
    elif family == "lpv":
        start = NOMINAL_ATTRACTOR + np.array([0.0, 0.2, 0.15]) + rng.uniform(-0.03, 0.03, 3)
        task["ds"] = _lpv_ds(rng, start)
    elif family == "modulated":
        task["ds"] = _modulated_ds(rng, start)
    else:
        task["ds"] = _linear_ds(rng, conservative=family == "linear_conservative")
    task["start"] = {"position_m": _floats(start)}
    task["controller"] = _controller(rng)
    _extras(rng, task)
    perturbation = {"profiles": _pushes(rng, start, until_s=0.6 * seconds)}
    changes = [] if family.startswith("public:") else _changes(rng, task, start, seconds)
    return Scenario(index, seed, family, PASSIVE_DS, task, perturbation, changes, seconds)
