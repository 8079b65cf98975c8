"""Controller B's gains the paper's way: "The stiffness was set to K = kI with k = 100, the
minimum value capable of reaching the final point of the task in free motion". The paper states
no damping.

- **k** (`stiffness_rule`): B with stiffness k, released from the start region's centre in the
  scene without the rack (free motion) on the arm with the experiment's joint friction, reaches
  the final point when its flange ends the run (15 s) within `REACHED_WITHIN_M` = 5 mm of the
  task's attractor, the seating tolerance of the outcomes. k is the smallest that does at every
  location: a doubling grid from `K_GRID_START` and a bisection to `K_RESOLUTION`, with the
  damping of the rule below at each k.
- **d**: critical damping on the arm's task-space inertia, d = 2 √(k m), with m the largest
  eigenvalue of the translational operational-space inertia Λ = (J_p M⁻¹ J_pᵀ)⁻¹ over the
  run's start poses (`largest_inertia_kg`): no direction of the flange's motion is
  underdamped. A simple impedance controller is tuned this way when nothing else is said; an
  underdamped one overshoots its reference, which is not the paper's point about B (its
  shortcut). The experiment sweeps d from 20 N·s/m, what an earlier version used, to this
  (`DAMPING_SWEEP_STEPS`), and reports the findings at each.
"""

from __future__ import annotations

import concurrent.futures
import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.robots import JointFriction
from pds.server.control.robot_model import FloatArray, RobotModel
from pds.server.experiments import plate_insertion as setup
from pds.server.experiments.bracket_search import SearchRangeError, smallest_passing
from pds.server.runtime.lockstep import run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend

REACHED_WITHIN_M = 0.005
"""B has reached the final point when its flange ends within this of the attractor [m]."""
K_GRID_START = 12.5
"""The first k tried [N/m]; the grid doubles from it."""
K_GRID_END = 3200.0
K_RESOLUTION = 0.02
"""The bisection stops when the bracket is this narrow, relative to its upper end."""
START_DAMPING_NS_PER_M = 20.0
"""The damping sweep's lower end: the earlier version's d [N·s/m]."""
DAMPING_SWEEP_STEPS = 4
"""How many damping values the sweep runs, evenly from `START_DAMPING_NS_PER_M` to critical."""
WORKERS = 2
B_STIFFNESS_N_PER_M = {"paper-ratio": 300.0, "published": 175.0}
"""k by the rule at each friction setting, found by `stiffness_rule` before the full run and
fixed here (the full run sweeps again and says whether it agrees)."""


def task_space_inertia_kg(robot: RobotModel, q: FloatArray) -> FloatArray:
    """Λ = (J_p M⁻¹ J_pᵀ)⁻¹ at `q`: the mass the flange's translation has, (3, 3) [kg]."""
    kin = robot.compute(q, np.zeros(robot.dof))
    jacobian = kin.jacobian[:3]
    mobility = jacobian @ np.linalg.solve(kin.mass_matrix, jacobian.T)
    inertia: FloatArray = np.linalg.inv(mobility)
    return inertia


def largest_inertia_kg(robot: RobotModel, starts: tuple[int | None, ...]) -> float:
    """The largest eigenvalue of Λ over the start poses of `starts` (seeds; None: the centre)."""
    return max(
        float(
            np.linalg.eigvalsh(
                task_space_inertia_kg(
                    robot, setup.start_configuration(robot, setup.start_position(seed))
                )
            ).max()
        )
        for seed in starts
    )


def critical_damping(stiffness_N_per_m: float, inertia_kg: float) -> float:
    """d = 2 √(k m) [N·s/m]."""
    return 2.0 * math.sqrt(stiffness_N_per_m * inertia_kg)


def damping_sweep(critical_Ns_per_m: float) -> list[float]:
    """`DAMPING_SWEEP_STEPS` values evenly from `START_DAMPING_NS_PER_M` to critical [N·s/m]."""
    return [
        round(float(value), 2)
        for value in np.linspace(START_DAMPING_NS_PER_M, critical_Ns_per_m, DAMPING_SWEEP_STEPS)
    ]


def free_motion_error(
    location: setup.Location,
    gains: setup.Gains,
    joint_friction: JointFriction | None,
    seconds: float,
    ds: str = setup.DEFAULT_DS,
    scene: Path | None = None,
) -> float:
    """B with `gains` from the start region's centre, without the rack: how far its flange
    ends from the attractor [m]."""
    robot = RobotModel()
    with tempfile.TemporaryDirectory(prefix="pds-free-") as folder:
        if scene is None:
            scene = Path(folder) / "free.xml"
            scene.write_text(setup.scene_xml(location, rack=False))
        q0 = setup.start_configuration(robot, setup.start_position(None))
        spec = setup.task(location, "B", q0, gains, ds=ds)
        backend = MujocoBackend(scene, joint_friction=joint_friction)
        result = run_lockstep(spec, PerturbationFile(), seconds, backend, robot)
    return float(result.summary["final_position_error_m"])


@dataclass(frozen=True)
class StiffnessTrial:
    stiffness_N_per_m: float
    damping_Ns_per_m: float
    final_error_m: float

    @property
    def reached(self) -> bool:
        return self.final_error_m <= REACHED_WITHIN_M


@dataclass(frozen=True)
class StiffnessSweep:
    """The smallest k that reaches the final point in free motion at one location."""

    location: str
    stiffness_N_per_m: float
    below_N_per_m: float
    trials: tuple[StiffnessTrial, ...]

    def as_dict(self) -> dict[str, Any]:
        return {
            "location": self.location,
            "stiffness_N_per_m": round(self.stiffness_N_per_m, 3),
            "below_N_per_m": round(self.below_N_per_m, 3),
            "trials": [
                {
                    "stiffness_N_per_m": round(t.stiffness_N_per_m, 3),
                    "damping_Ns_per_m": round(t.damping_Ns_per_m, 3),
                    "final_error_mm": round(1e3 * t.final_error_m, 3),
                    "reached": t.reached,
                }
                for t in self.trials
            ],
        }


def _sweep_location(
    location: setup.Location,
    joint_friction: JointFriction | None,
    seconds: float,
    ds: str,
    inertia_kg: float,
) -> StiffnessSweep:
    trials: list[StiffnessTrial] = []

    def reaches(k: float) -> bool:
        d = critical_damping(k, inertia_kg)
        error = free_motion_error(location, setup.Gains(20.0, k, d), joint_friction, seconds, ds)
        trials.append(StiffnessTrial(k, d, error))
        return trials[-1].reached

    try:
        above, below = smallest_passing(reaches, K_GRID_START, K_GRID_END, K_RESOLUTION)
    except SearchRangeError as err:
        outcome = "already reaches" if err.passed else "does not reach"
        raise RuntimeError(f"{location.name}: k = {err.value:g} N/m {outcome}") from err
    return StiffnessSweep(location.name, above, below, tuple(trials))


def stiffness_rule(
    joint_friction: JointFriction | None,
    seconds: float,
    locations: tuple[setup.Location, ...] = setup.LOCATIONS,
    ds: str = setup.DEFAULT_DS,
    inertia_kg: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[StiffnessSweep]:
    """The smallest k that reaches the final point in free motion, per location (the rule's k
    is the largest of them), critically damped on `inertia_kg` (default: the largest over the
    runs' starts, `largest_inertia_kg`)."""
    if inertia_kg is None:
        inertia_kg = largest_inertia_kg(RobotModel(), (None, 0, 1, 2, 3, 4))
    with concurrent.futures.ProcessPoolExecutor(WORKERS) as pool:
        futures = [
            pool.submit(_sweep_location, location, joint_friction, seconds, ds, inertia_kg)
            for location in locations
        ]
        found = []
        for future in futures:
            found.append(future.result())
            if progress is not None:
                last = found[-1]
                progress(f"B's k at {last.location}: {last.stiffness_N_per_m:.4g} N/m")
    return found
