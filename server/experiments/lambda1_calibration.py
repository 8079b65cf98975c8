"""λ_1 chosen the paper's way: the smallest value that starts the arm moving from the points of
departure against its joint friction (Kronander & Billard chose λ_1 = 20 N·s/m as "the minimal
value capable of overcoming static joint friction at the point of departure"), and the
friction scaled until that value is the paper's (`paper_ratio_scale`).

**Starts moving**: controller A of the plate-insertion experiment, with λ_1 in place of its 20
and everything else as in the experiment (λ_2 = λ_3 = 200 N·s/m, the full 10 J tank, rotation
damped at 4 N·m·s/rad, the learned DS), released at rest from a start pose on the arm with the
given joint friction, takes the flange out of a `BALL_M` = 5 cm ball around where it started
within `WINDOW_S` = 4 s. The points of departure are the start region's centre and the five
seeded starts of the experiment's runs (`STARTS`), at every location: the λ_1 that starts the
arm is the largest of those eighteen calibrations, since the paper's runs all started "somewhere
in a small region" and its λ_1 started every one.

Why 5 cm and not less: MuJoCo's friction is a soft constraint, and the learned DS is slow at
its start, where the demonstrations start at rest. With a 1 mm ball, the calibration gave a λ_1
with which the flange crept 10 mm in 4 s from the centre and not at all from two of the seeded
starts, while 1.5 times it carried the plate to the rack. A λ_1 that creeps has not overcome
static friction; one that leaves 5 cm behind has (fixed before the full run).

At rest the damping does nothing and the command is λ_1 times a fixed force, φ = f_C + β_R f_R
at the start (the gates do not depend on λ_1 there), so the joint torque beyond gravity
compensation is λ_1 J_pᵀ φ. A joint breaks away once that exceeds its Coulomb friction: the
quasi-static prediction is λ_1,qs = min_j F_c,j / |(J_pᵀ φ)_j|. The search measures the real
thing, which lies above it: once a joint slides, λ_2 = λ_3 = 200 N·s/m damps every motion off
the flow, the flow is slow near the start, and a stuck joint creeps a little.

The search: λ_1 on a doubling grid from `GRID_START` until the arm departs, then bisection
between the last value that did not and the first that did, to `RESOLUTION` (relative).
"""

from __future__ import annotations

import concurrent.futures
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

BALL_M = 0.05
"""The flange has departed when it leaves a ball of this radius around its start [m]."""
WINDOW_S = 4.0
"""… within this time from release [s]."""
STARTS: tuple[int | None, ...] = (None, 0, 1, 2, 3, 4)
"""The points of departure: the start region's centre (None) and the runs' seeded starts."""
GRID_START = 0.25
"""The first λ_1 tried [N·s/m]; the grid doubles from it."""
GRID_END = 256.0
"""The largest λ_1 the grid tries [N·s/m]; past it the search gives up."""
RESOLUTION = 0.01
"""The bisection stops when the bracket is this narrow, relative to its upper end."""
WORKERS = 2


@dataclass(frozen=True)
class Trial:
    """One release: λ_1 [N·s/m] and the flange's largest distance from its start [m]."""

    lambda_1_Ns_per_m: float
    displacement_m: float

    @property
    def moved(self) -> bool:
        return self.displacement_m > BALL_M


@dataclass(frozen=True)
class Calibration:
    """The smallest λ_1 that starts the arm from one start at one location, and how it was found.

    Attributes:
        location: The location's name (its attractor sets f at the start).
        start: The start's seed (None: the start region's centre).
        lambda_1_Ns_per_m: The upper end of the final bracket: the smallest λ_1 tried that
            moved the flange out of the ball [N·s/m].
        below_Ns_per_m: The lower end: the largest λ_1 tried that did not [N·s/m].
        quasi_static_Ns_per_m: λ_1,qs, where the first joint's friction is exceeded at rest.
        breakaway_joint: The joint (0-based) that breaks away first, by the prediction.
        trials: Every release, in the order tried.
    """

    location: str
    start: int | None
    lambda_1_Ns_per_m: float
    below_Ns_per_m: float
    quasi_static_Ns_per_m: float
    breakaway_joint: int
    trials: tuple[Trial, ...]

    def as_dict(self) -> dict[str, Any]:
        return {
            "location": self.location,
            "start": "centre" if self.start is None else f"seed {self.start}",
            "lambda_1_Ns_per_m": round(self.lambda_1_Ns_per_m, 4),
            "below_Ns_per_m": round(self.below_Ns_per_m, 4),
            "quasi_static_Ns_per_m": round(self.quasi_static_Ns_per_m, 4),
            "breakaway_joint": self.breakaway_joint + 1,
            "trials": [
                {
                    "lambda_1_Ns_per_m": round(t.lambda_1_Ns_per_m, 4),
                    "displacement_mm": round(1e3 * t.displacement_m, 4),
                    "moved": t.moved,
                }
                for t in self.trials
            ],
        }


class _DepartedError(Exception):
    """Raised from a release's observer once the flange has left the ball: the rest of the
    window would tell nothing more."""


def release(
    location: setup.Location,
    lambda_1: float,
    robot: RobotModel,
    scene: Path,
    joint_friction: JointFriction | None,
    seconds: float = WINDOW_S,
    ds: str = setup.DEFAULT_DS,
    start: int | None = None,
) -> tuple[float, FloatArray]:
    """Controller A with `lambda_1` and the task DS of kind `ds`, released at rest from the
    start `start` (a run's seed; None: the start region's centre) for `seconds`, or until the
    flange leaves the ball: the flange's largest distance from its start [m], and the
    commanded force of the first tick (at rest: λ_1 φ) [N]."""
    q0 = setup.start_configuration(robot, setup.start_position(start))
    spec = setup.task(location, "A", q0, setup.Gains(lambda_1_Ns_per_m=lambda_1), ds=ds)
    backend = MujocoBackend(scene, joint_friction=joint_friction)
    origin: FloatArray | None = None  # where the first step left the flange
    farthest = [0.0]
    first_force: list[FloatArray] = []

    def observe(_k: int) -> None:
        nonlocal origin
        position = backend.ee_position()
        if origin is None:
            origin = position
        farthest[0] = max(farthest[0], float(np.linalg.norm(position - origin)))
        if farthest[0] > BALL_M:
            raise _DepartedError

    try:
        result = run_lockstep(spec, PerturbationFile(), seconds, backend, robot, observe=observe)
        first_force.append(result.log.data["command_force"][0].copy())
    except _DepartedError:
        pass
    if not first_force:  # departed: the first tick's force, again, from a one-tick run
        backend = MujocoBackend(scene, joint_friction=joint_friction)
        one_tick = run_lockstep(spec, PerturbationFile(), backend.period_s, backend, robot)
        first_force.append(one_tick.log.data["command_force"][0].copy())
    return farthest[0], first_force[0]


def quasi_static(
    robot: RobotModel,
    force_per_lambda_N_s_per_m: FloatArray,
    friction: JointFriction,
    start: int | None = None,
) -> tuple[float, int]:
    """λ_1,qs = min_j F_c,j / |(J_pᵀ φ)_j| at the start pose, and the joint j that attains it."""
    q0 = setup.start_configuration(robot, setup.start_position(start))
    kin = robot.compute(q0, np.zeros(robot.dof))
    load = np.abs(kin.jacobian[:3].T @ force_per_lambda_N_s_per_m)
    coulomb = np.asarray(friction.coulomb_Nm)
    ratios = np.divide(coulomb, load, out=np.full_like(coulomb, np.inf), where=load > 0.0)
    joint = int(np.argmin(ratios))
    return float(ratios[joint]), joint


def calibrate(
    location: setup.Location,
    scene: Path,
    joint_friction: JointFriction,
    robot: RobotModel | None = None,
    ds: str = setup.DEFAULT_DS,
    start: int | None = None,
) -> Calibration:
    """The smallest λ_1 that starts the arm from the start `start` at `location` with the task
    DS of kind `ds` (see the module).

    Raises:
        RuntimeError: Even `GRID_END` does not start it, or `GRID_START` already does.
    """
    robot = robot or RobotModel()
    trials: list[Trial] = []
    force_per_lambda: FloatArray | None = None

    def moves(lambda_1: float) -> bool:
        nonlocal force_per_lambda
        distance, force = release(
            location, lambda_1, robot, scene, joint_friction, ds=ds, start=start
        )
        if force_per_lambda is None:
            force_per_lambda = force / lambda_1
        trials.append(Trial(lambda_1, distance))
        return trials[-1].moved

    try:
        above, below = smallest_passing(moves, GRID_START, GRID_END, RESOLUTION)
    except SearchRangeError as err:
        outcome = "already starts the arm: lower GRID_START" if err.passed else "does not start it"
        raise RuntimeError(f"{location.name}: λ_1 = {err.value:g} N·s/m {outcome}") from err
    assert force_per_lambda is not None
    predicted, joint = quasi_static(robot, force_per_lambda, joint_friction, start)
    return Calibration(location.name, start, above, below, predicted, joint, tuple(trials))


def _calibrate_in_worker(
    location: setup.Location, joint_friction: JointFriction, ds: str, start: int | None
) -> Calibration:
    """`calibrate` in a worker process, on a scene of its own."""
    with tempfile.TemporaryDirectory(prefix="pds-lambda1-") as folder:
        scene = Path(folder) / "scene.xml"
        scene.write_text(setup.scene_xml(location))
        return calibrate(location, scene, joint_friction, RobotModel(), ds, start)


def calibrate_all(
    joint_friction: JointFriction,
    locations: tuple[setup.Location, ...] = setup.LOCATIONS,
    ds: str = setup.DEFAULT_DS,
    starts: tuple[int | None, ...] = STARTS,
) -> list[Calibration]:
    """`calibrate` at each location from each start, in `WORKERS` processes; in that order."""
    jobs = [(location, start) for location in locations for start in starts]
    with concurrent.futures.ProcessPoolExecutor(WORKERS) as pool:
        futures = [
            pool.submit(_calibrate_in_worker, location, joint_friction, ds, start)
            for location, start in jobs
        ]
        return [future.result() for future in futures]


def starting_lambda_1(calibrations: list[Calibration]) -> float:
    """The λ_1 that starts the arm from every start: the largest calibration [N·s/m]."""
    return max(c.lambda_1_Ns_per_m for c in calibrations)


PAPER_LAMBDA_1_NS_PER_M = 20.0
"""The paper's λ_1, "the minimal value capable of overcoming static joint friction"."""
SCALE_TOLERANCE = 0.02
"""The friction's scale is found when the calibration is within this of the paper's λ_1
(relative): twice the calibration's own resolution."""
SCALE_STEPS = 6


@dataclass(frozen=True)
class ScaleStep:
    """One try of the friction's scale: the scale and what the calibration gave with it."""

    scale: float
    calibrations: tuple[Calibration, ...]

    @property
    def lambda_1_Ns_per_m(self) -> float:
        return starting_lambda_1(list(self.calibrations))


def paper_ratio_scale(
    published: JointFriction,
    locations: tuple[setup.Location, ...] = setup.LOCATIONS,
    ds: str = setup.DEFAULT_DS,
    starts: tuple[int | None, ...] = STARTS,
    progress: Callable[[str], None] | None = None,
) -> list[ScaleStep]:
    """The scale of the `published` friction at which the calibration gives the paper's λ_1 as
    the smallest that starts the arm from every start at every location, and every try on the
    way (the last is the answer).

    The breakaway λ_1 grows with the friction about in proportion (exactly so at rest,
    λ_1,qs = min_j F_c,j / |(J_pᵀ φ)_j|), so each try scales by the paper's λ_1 over the
    last calibration's.

    Raises:
        RuntimeError: No scale within `SCALE_TOLERANCE` in `SCALE_STEPS` tries.
    """
    steps: list[ScaleStep] = []
    scale = 1.0
    for _ in range(SCALE_STEPS):
        friction = setup.scaled_friction(published, scale)
        step = ScaleStep(scale, tuple(calibrate_all(friction, locations, ds, starts)))
        steps.append(step)
        if progress is not None:
            progress(f"friction × {scale:.4g}: λ_1 = {step.lambda_1_Ns_per_m:.4g} N·s/m")
        ratio = PAPER_LAMBDA_1_NS_PER_M / step.lambda_1_Ns_per_m
        if abs(ratio - 1.0) <= SCALE_TOLERANCE:
            return steps
        scale = round(scale * ratio, 3)
    raise RuntimeError(
        f"no friction scale gave λ_1 = {PAPER_LAMBDA_1_NS_PER_M:g} N·s/m in {SCALE_STEPS} tries"
    )
