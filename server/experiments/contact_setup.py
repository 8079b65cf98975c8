"""The contact experiment's setup: a tool on the arm polishes a table in circles at a set normal
force, with the passive DS (the force term through the tank) against impedance control with the
force fed forward (Amanhoud, Khoramshahi & Billard, RSS 2019; docs/contact.md).

The setup, in the world frame of the arm's base (x forward, z up):

- **Tool and table**: the simulator's "table" scene (`sim_backend.scenes`): a sphere of radius
  `TOOL_RADIUS_M` centred on the end-effector point, so its contact with a plane lies straight
  below the controlled point whatever the tool's tilt, and a table whose top is at
  `TABLE_TOP_Z_M`, held by a mocap body so that a run can remove it or lower it at once. The
  task's surface is where the controlled point meets it: the table's top raised by the tool's
  radius.
- **Motion**: a limit cycle on the surface, a circle of `CIRCLE_RADIUS_M` about
  `CIRCLE_CENTER_M` at `CIRCLE_SPEED_M_PER_S`, started `START_HEIGHT_M` above its first point,
  the tool pointing down.
- **Controllers** (`controller_spec`): A, the passive DS with λ = `LAMBDAS`, approach rate
  k_n = `APPROACH_RATE_PER_S` (so the normal stiffness λ_1 k_n = 300 N/m) and a tank of
  `TANK_CAPACITY_J`; B, the DS on the surface integrated open loop and tracked by impedance,
  K = `B_STIFFNESS_N_PER_M` (the same normal stiffness as A's) with critical damping for the
  tool's task-space mass, plus the force fed forward. Both apply the same force term
  γ(d) F_d (−n).
- **Surface events** (`SurfaceEvent`): at `EVENT_S` the table is removed (moved 1 m down) or
  lowered by `LOWERED_BY_M`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec, parse_task
from pds.server.control.inverse_kinematics import solve_pose, solve_position
from pds.server.control.robot_model import FloatArray, RobotModel
from pds.server.runtime.lockstep import RunResult, run_lockstep
from pds.sim_backend import scenes
from pds.sim_backend.mujoco_backend import MujocoBackend

TABLE_TOP_Z_M = scenes.TABLE_TOP_Z_M
TOOL_RADIUS_M = scenes.TOOL_RADIUS_M
FRICTION = scenes.FRICTION
SURFACE_Z_M = scenes.SURFACE_Z_M
CIRCLE_CENTER_M = (0.6, 0.0, SURFACE_Z_M)
CIRCLE_RADIUS_M = 0.10
CIRCLE_SPEED_M_PER_S = 0.10
START_HEIGHT_M = 0.06
LAMBDAS = (100.0, 200.0, 200.0)
APPROACH_RATE_PER_S = 3.0
ACTIVATION_DISTANCE_M = 0.01
TANK_CAPACITY_J = 4.0
TANK_INITIAL_J = 3.0
B_STIFFNESS_N_PER_M = LAMBDAS[0] * APPROACH_RATE_PER_S
B_DAMPING_NS_PER_M = 60.0
"""About critical for the tool's task-space mass at the start (≈ 3 kg at K = 300 N/m)."""
ROTATION_DAMPING_NMS_PER_RAD = 4.0
EVENT_S = 8.0
LOWERED_BY_M = 0.02
REMOVED_BY_M = 1.0
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])

INTEGRAL_GAIN_PER_S = 2.0
"""A+I's integral correction of the measured force, dF_i/dt = k_i (F_d − F_n) [1/s]."""
INTEGRAL_LIMIT_RATIO = 1.0
SPENT_TANK_INITIAL_J = 1.6
"""The nearly spent tank's start: what polishing at 20 N has left in it by `EVENT_S` is less
than what the force would do sinking into the space the table left."""

EventKind = Literal["none", "removed", "lowered"]


@dataclass(frozen=True)
class Variant:
    """A controller as the experiment runs it.

    Attributes:
        name: As the results name it: "A" (the passive DS), "A+I" (with the integral
            correction), "B" (hybrid impedance with force feed-forward), "A, tank nearly spent",
            "A without tank" (the negative control: the same law, the tank bypassed).
        kind: "passive_ds" or "baseline_impedance".
        integral_gain_per_s: k_i of the force correction (0: none).
        tank_initial_J: The tank's start [J].
        bypass_tank: The negative control.
    """

    name: str
    kind: Literal["passive_ds", "baseline_impedance"] = "passive_ds"
    integral_gain_per_s: float = 0.0
    tank_initial_J: float = TANK_INITIAL_J
    bypass_tank: bool = False


A = Variant("A")
A_INTEGRAL = Variant("A+I", integral_gain_per_s=INTEGRAL_GAIN_PER_S)
B = Variant("B", kind="baseline_impedance")
A_SPENT = Variant("A, tank nearly spent", tank_initial_J=SPENT_TANK_INITIAL_J)
A_UNTANKED = Variant("A without tank", bypass_tank=True)


@dataclass(frozen=True)
class SurfaceEvent:
    """What happens to the table at `at_s` [s]: nothing, removed, or lowered."""

    kind: EventKind = "none"
    at_s: float = EVENT_S

    @property
    def drop_m(self) -> float:
        """How far the table goes down [m]."""
        return {"none": 0.0, "removed": REMOVED_BY_M, "lowered": LOWERED_BY_M}[self.kind]


def start_position() -> FloatArray:
    """Above the circle's first point (its −y point) by `START_HEIGHT_M` [m]."""
    cx, cy, cz = CIRCLE_CENTER_M
    return np.array([cx, cy - CIRCLE_RADIUS_M, cz + START_HEIGHT_M])


def start_configuration(robot: RobotModel) -> FloatArray:
    """Joint angles with the tool at `start_position`, pointing down."""
    position = start_position()
    return solve_pose(robot, position, TOOL_DOWN, solve_position(robot, position))


def controller_spec(variant: Variant) -> dict[str, Any]:
    """The controller section of a run's task."""
    if variant.kind == "baseline_impedance":
        return {
            "type": "baseline_impedance",
            "stiffness_N_per_m": B_STIFFNESS_N_PER_M,
            "damping_Ns_per_m": B_DAMPING_NS_PER_M,
        }
    return {
        "type": "passive_ds",
        "lambdas_Ns_per_m": list(LAMBDAS),
        "tank": {"capacity_J": TANK_CAPACITY_J, "initial_J": variant.tank_initial_J},
        "bypass_tank": variant.bypass_tank,
    }


def task(variant: Variant, force_N: float, start_q: FloatArray) -> TaskSpec:
    """The polishing task at the normal force `force_N` for `variant`."""
    return parse_task(
        {
            "name": f"contact-{variant.name}-{force_N:g}N",
            "ds": {
                "type": "limit_cycle",
                "center": list(CIRCLE_CENTER_M),
                "axis": [0.0, 0.0, 1.0],
                "radius_m": CIRCLE_RADIUS_M,
                "speed_m_per_s": CIRCLE_SPEED_M_PER_S,
            },
            "controller": controller_spec(variant),
            "orientation": {"damping_Nms_per_rad": ROTATION_DAMPING_NMS_PER_RAD},
            "contact": {
                "surface": {"point_m": list(CIRCLE_CENTER_M), "normal": [0.0, 0.0, 1.0]},
                "force_N": force_N,
                "approach_rate_per_s": APPROACH_RATE_PER_S,
                "activation_distance_m": ACTIVATION_DISTANCE_M,
                "force_integral_gain_per_s": variant.integral_gain_per_s,
                "integral_limit_ratio": INTEGRAL_LIMIT_RATIO,
            },
            "start": {"q_rad": [float(v) for v in start_q]},
        }
    )


@dataclass
class ContactRun:
    """One run: its lockstep result and the table's height at each tick [m]."""

    variant: Variant
    force_N: float
    event: SurfaceEvent
    result: RunResult
    table_top_z_m: FloatArray


def run_one(
    variant: Variant,
    force_N: float,
    event: SurfaceEvent,
    seconds: float,
    robot: RobotModel,
) -> ContactRun:
    """One run of `variant` pressing with `force_N`, the table moved by `event`."""
    spec = task(variant, force_N, start_configuration(robot))
    backend = MujocoBackend.for_robot(robot.name, scene="table")
    table = backend.model.body("table").mocapid[0]
    ticks = round(seconds / backend.period_s)
    event_tick = math.inf if event.kind == "none" else round(event.at_s / backend.period_s)

    def observe(k: int) -> None:
        if k + 1 == event_tick:  # after step k: the state of tick k + 1 has no table under it
            backend.data.mocap_pos[table, 2] -= event.drop_m

    result = run_lockstep(spec, PerturbationFile(), seconds, backend, robot, observe=observe)
    heights = np.full(ticks, TABLE_TOP_Z_M)
    if event.kind != "none":
        heights[int(event_tick) :] -= event.drop_m
    return ContactRun(variant, force_N, event, result, heights)
