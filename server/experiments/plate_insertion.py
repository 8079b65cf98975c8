"""The paper's experiment (Kronander & Billard, section V): insert a plate into a dish rack whose
slot is not where the task's DS expects it; passive DS (controller A) against the DS integrated
open loop and tracked by impedance (controller B).

The setup, in the world frame of the arm's base (x forward, z up); the motion runs in the YZ
plane, as in the paper's Fig. 4:

- **Plate**: a disk 0.20 m across and 0.01 m thick held rigidly by the flange, 0.01 to 0.21 m
  beyond it, its plane containing the tool's x and z axes. It adds no mass (the arm file takes
  inertias from its <inertial> elements only), so the controller's model (pinocchio, the plain
  arm file) and the simulated arm stay identical.
- **Rack**: a base board whose top is at `BASE_TOP_Z`, and four walls (rows of tines) across y,
  0.01 m thick, 0.10 m tall, with 0.05 m slots between them (a dish rack's tine spacing); the
  middle slot is the target.
  The rack is static; plate–rack and arm–rack contacts are MuJoCo's soft contacts.
- **Start**: beside the rack at about its height, as in the paper's Fig. 2: the plate's lower
  edge 1 cm below the wall tops, 0.27–0.37 m before the target slot along y. The flange points
  straight down with the plate's plane parallel to the walls (solved by IK), somewhere in a
  2 × 4 × 4 cm box (seeded) around `START_CENTER`. The straight line from there to the
  attractor runs into the side of the rack's first wall.
- **Task DS**: by default the LMDS learned from generated demonstrations
  (`plate_demonstrations`, `DEFAULT_DS`), as the paper's was learned; the earlier hand-shaped
  DS (`task_ds`) stays as an option. The hand-shaped one is LMDS-style, a linear DS toward the
  attractor reshaped by one local rotation about x. Its linear part converges
  `CROSSING_RATIO` = 6 times faster across y than in height, and the rotation, centred just
  ahead of the start, turns the first part of the flow upward, so the motion rises over the
  rack's outer walls before it comes down. Its gain, `APPROACH_RATE_PER_S`, is its rate of
  convergence in height.
- **Three perturbed locations**: the rack is placed at three positions along y, and at each the
  DS attractor lies behind the seated plate position: deeper (so the plate presses on the
  rack's base, as in the paper's setup) and offset along y by a few millimetres.
- **Controllers** (`Gains`): A, passive DS with s̄ = s(0) = 10 J, λ_1 = 20, λ_2 = λ_3 = 200
  N·s/m. B, the DS integrated open loop from the start and tracked with K = kI, D = dI, k and d
  by the rules of `plate_b_gains`. Rotation damped at 4 N·m·s/rad in both; no posture spring.
- **Joint friction** (`FRICTION_SETTINGS`): the simulated arm has the iiwa14 profile's
  published joint friction (`protocol.robots`, docs/robots.md), scaled by
  `PAPER_RATIO_FRICTION_SCALE` so that the paper's λ_1 = 20 is the smallest that starts the arm
  (`lambda1_calibration`), or as published; the controllers' model has none.

The figures of merit per run are `plate_outcomes`'; `plate_insertion_report` runs the whole
experiment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.robots import IIWA14, JointFriction
from pds.protocol.task import TaskSpec, parse_task
from pds.server.control.curves import integrate_curve
from pds.server.control.factory import build_task_ds
from pds.server.control.inverse_kinematics import solve_pose, solve_position
from pds.server.control.robot_model import FloatArray, RobotModel
from pds.server.runtime.lockstep import RunResult, run_lockstep
from pds.sim_backend.mujoco_backend import DEFAULT_MODEL_PATH, MujocoBackend

RACK_X_M = 0.6
BASE_TOP_Z_M = 0.10
WALL_HEIGHT_M = 0.10
WALL_THICKNESS_M = 0.01
SLOT_WIDTH_M = 0.05
WALLS = 4
RACK_LENGTH_X_M = 0.30

PLATE_RADIUS_M = 0.10
PLATE_HALF_THICKNESS_M = 0.005
PLATE_CENTER_BEYOND_FLANGE_M = 0.11
"""The plate is a disk standing in the tool's XZ plane, its top edge 1 cm below the flange."""
PLATE_BOTTOM_BELOW_FLANGE_M = PLATE_CENTER_BEYOND_FLANGE_M + PLATE_RADIUS_M

START_CENTER_M = (0.6, -0.15, 0.40)
START_HALF_RANGE_M = (0.01, 0.02, 0.02)
SEATED_EE_Z_M = BASE_TOP_Z_M + PLATE_BOTTOM_BELOW_FLANGE_M
"""Flange height with the plate standing on the rack's base."""


@dataclass(frozen=True)
class Location:
    """One perturbed rack location and where the task's attractor lies behind it."""

    name: str
    slot_y_m: float
    attractor_behind_m: tuple[float, float]
    """(Δy, Δz) of the attractor from the seated flange position; Δz < 0 is deeper."""


LOCATIONS = (
    Location("location-1", 0.12, (0.0, -0.03)),
    Location("location-2", 0.17, (0.006, -0.04)),
    Location("location-3", 0.22, (-0.006, -0.05)),
)

assert IIWA14.joint_friction is not None
JOINT_FRICTION: JointFriction = IIWA14.joint_friction
"""The iiwa14 profile's published joint friction (docs/robots.md, "Joint friction")."""
PAPER_RATIO_FRICTION_SCALE = 1.588
"""The published friction scaled by this has the paper's ratio to the drive: the λ_1
calibration (`lambda1_calibration`, with the learned DS) gives λ_1 = 20 N·s/m, the paper's, as
the smallest that starts the arm at every location. Found by `pds experiment plate-insertion
--calibrate-friction` before the full run, and fixed here."""


def scaled_friction(friction: JointFriction, scale: float) -> JointFriction:
    """`friction` with its Coulomb and viscous figures times `scale`."""
    return JointFriction(
        tuple(scale * value for value in friction.coulomb_Nm),
        tuple(scale * value for value in friction.viscous_Nms_per_rad),
        f"{friction.source}; scaled by {scale:g} to the paper's ratio of friction to drive "
        "(docs/experiments/plate-insertion)",
    )


FRICTION_SETTINGS: dict[str, JointFriction] = {
    "paper-ratio": scaled_friction(JOINT_FRICTION, PAPER_RATIO_FRICTION_SCALE),
    "published": JOINT_FRICTION,
}
"""The experiment's two friction settings: the published figures at the paper's ratio to the
drive (the experiment's own), and as published."""


@dataclass(frozen=True)
class Gains:
    """The controllers' gains: A's λ_1 (its λ_2 = λ_3 = 200 N·s/m and 10 J tank are fixed), B's
    stiffness k and damping d (K = k I, D = d I), and both controllers' rotational spring
    toward the start orientation (the paper's has none: rotation is only damped)."""

    lambda_1_Ns_per_m: float = 20.0
    stiffness_N_per_m: float = 100.0
    damping_Ns_per_m: float = 20.0
    orientation_stiffness_Nm_per_rad: float = 0.0

    def controller(self, name: str) -> dict[str, Any]:
        """The controller spec of A or B (JSON of the task's `controller`)."""
        if name == "A":
            return {
                "type": "passive_ds",
                "lambdas_Ns_per_m": [self.lambda_1_Ns_per_m, 200.0, 200.0],
                "tank": {"capacity_J": 10.0, "initial_J": 10.0},
            }
        if name == "B":
            return {
                "type": "baseline_impedance",
                "stiffness_N_per_m": self.stiffness_N_per_m,
                "damping_Ns_per_m": self.damping_Ns_per_m,
            }
        raise ValueError(f"controller: expected A or B, got {name!r}")


CONTROLLERS = ("A", "B")


def slot_target(location: Location) -> FloatArray:
    """The flange position with the plate seated in the middle of the target slot [m]."""
    return np.array([RACK_X_M, location.slot_y_m, SEATED_EE_Z_M])


def attractor(location: Location) -> FloatArray:
    dy, dz = location.attractor_behind_m
    return slot_target(location) + np.array([0.0, dy, dz])


APPROACH_RATE_PER_S = 0.5
"""The DS's rate of convergence in height (and along x) [1/s], so near the attractor A's push
is about λ_1 · 0.5 per metre. Chosen, before the runs, as the largest that keeps the DS's speed
at the start near the controllers' speed limit (1 m/s, past which they add damping): 0.81,
0.98 and 1.09 m/s at the three locations. The three public LASA models in
`../shared/data/public-ds-models` converge at 0.15–5.5 /s near their attractors, so the choice
is within what learned models do."""
CROSSING_RATIO = 6.0
"""How much faster the DS converges across y than in height."""
LIFT_ANGLE_RAD = 0.8
LIFT_RADIUS_M = 0.25
LIFT_CENTER_AHEAD_M = 0.03
"""The LMDS rotation that lifts the motion: its angle at the centre, the radius of its ball, and
how far the centre lies ahead of the start region's along y (the attractors of all three
locations stay outside the ball, as LMDS requires)."""
ROTATION_DAMPING_NMS_PER_RAD = 4.0
"""The paper's rotational damping, both controllers."""


def task_ds(location: Location, approach_rate: float = APPROACH_RATE_PER_S) -> dict[str, Any]:
    """The task DS (JSON of a `ModulatedDSSpec`), the module docstring's; `approach_rate`
    [1/s] in place of `APPROACH_RATE_PER_S`."""
    goal = attractor(location)
    start = np.asarray(START_CENTER_M)
    gains = approach_rate * np.array([1.0, CROSSING_RATIO, 1.0])
    return {
        "type": "modulated",
        "base": {"type": "linear", "A": (-np.diag(gains)).tolist(), "attractor": goal.tolist()},
        "modulations": [
            {
                "type": "local_rotation",
                "center": (start + np.array([0.0, LIFT_CENTER_AHEAD_M, 0.0])).tolist(),
                "radius": LIFT_RADIUS_M,
                "angle": LIFT_ANGLE_RAD,
                "axis": [1.0, 0.0, 0.0],
            }
        ],
    }


DS_KINDS = ("hand-shaped", "learned")
DEFAULT_DS = "learned"
"""The task DSs: `task_ds` (shaped by hand, the committed run's), or the LMDS learned from the
committed demonstrations (`plate_demonstrations.learned_task_ds`)."""


def task_ds_of(location: Location, ds: str, approach_rate: float = APPROACH_RATE_PER_S) -> Any:
    """The task DS of kind `ds` (`DS_KINDS`); `approach_rate` is the hand-shaped one's."""
    if ds == "hand-shaped":
        return task_ds(location, approach_rate)
    if ds == "learned":
        from pds.server.experiments.plate_demonstrations import DEMONSTRATIONS, learned_task_ds

        return learned_task_ds(DEMONSTRATIONS, location)
    raise ValueError(f"ds: expected one of {', '.join(DS_KINDS)}, got {ds!r}")


def task(
    location: Location,
    controller: str,
    start_q: FloatArray,
    gains: Gains = Gains(),
    approach_rate: float = APPROACH_RATE_PER_S,
    ds: str = DEFAULT_DS,
) -> TaskSpec:
    """The task of a run of `controller` with `gains` and the DS of kind `ds` (the hand-shaped
    one with the gain `approach_rate` [1/s])."""
    spec = gains.controller(controller)
    return parse_task(
        {
            "name": f"plate-insertion-{location.name}-{controller}",
            "ds": task_ds_of(location, ds, approach_rate),
            "controller": spec,
            "orientation": {
                "damping_Nms_per_rad": ROTATION_DAMPING_NMS_PER_RAD,
                "stiffness_Nm_per_rad": gains.orientation_stiffness_Nm_per_rad,
            },
            # The paper's controllers have no joint-limit zone, so it is off here too. (With
            # the first IK solution, the wrist roll came within 8° of its stop, inside the
            # default zone, whose spring then turned the plate; `start_configuration` now keeps
            # the wrist far from its stops, so the zone would not act anyway.)
            "limits": {
                "joint_limit_zone": {"stiffness_Nm_per_rad": 0.0, "damping_Nms_per_rad": 0.0}
            },
            "start": {"q_rad": [float(v) for v in start_q]},
        }
    )


# -- the scene --------------------------------------------------------------------------------


def scene_xml(location: Location, arm_file: Path = DEFAULT_MODEL_PATH, rack: bool = True) -> str:
    """The arm's MJCF with the plate on its flange and the rack at `location` (without `rack`:
    free motion, nothing to touch)."""
    text = arm_file.read_text()
    flange_site = '<site name="ee" pos="0 0 0.045"'
    if flange_site not in text:
        raise ValueError(f"{arm_file}: no flange site {flange_site!r} to mount the plate on")
    # A cylinder's axis is its local z: turned onto the tool's y, the disk is the tool's XZ plane.
    plate = (
        f'<geom name="plate" type="cylinder" size="{PLATE_RADIUS_M} {PLATE_HALF_THICKNESS_M}" '
        f'pos="0 0 {0.045 + PLATE_CENTER_BEYOND_FLANGE_M}" quat="0.70710678 0.70710678 0 0" '
        'contype="4" conaffinity="0" rgba="0.3 0.55 0.9 1"/>\n'
        "                    "
    )
    text = text.replace(flange_site, plate + flange_site, 1)
    if not rack:
        return text
    return text.replace("</worldbody>", _rack_xml(location) + "  </worldbody>", 1)


def _rack_xml(location: Location) -> str:
    """Static rack geoms; contype 1 / conaffinity 6: they touch the plate (4) and the arm (2)."""
    geoms = []
    base_center_z = BASE_TOP_Z_M - 0.01
    half_y = 0.5 * (WALLS * WALL_THICKNESS_M + (WALLS - 1) * SLOT_WIDTH_M) + 0.03
    geoms.append(
        f'<geom name="rack_base" type="box" pos="{RACK_X_M} {location.slot_y_m} {base_center_z}" '
        f'size="{RACK_LENGTH_X_M / 2 + 0.02} {half_y} 0.01"/>'
    )
    for y in wall_positions(location):
        geoms.append(
            f'<geom name="rack_wall_{len(geoms)}" type="box" '
            f'pos="{RACK_X_M} {y} {BASE_TOP_Z_M + WALL_HEIGHT_M / 2}" '
            f'size="{RACK_LENGTH_X_M / 2} {WALL_THICKNESS_M / 2} {WALL_HEIGHT_M / 2}"/>'
        )
    style = '<geom contype="1" conaffinity="6" rgba="0.55 0.55 0.6 1" '
    body = "\n      ".join(g.replace("<geom ", style) for g in geoms)
    return f'    <body name="rack" pos="0 0 0">\n      {body}\n    </body>\n'


def wall_positions(location: Location) -> list[float]:
    """The walls' centres along y, symmetric about the target slot (the middle one)."""
    pitch = SLOT_WIDTH_M + WALL_THICKNESS_M
    return [location.slot_y_m + (i - (WALLS - 1) / 2) * pitch for i in range(WALLS)]


# -- one run ----------------------------------------------------------------------------------


TOOL_ROTATION = np.diag([1.0, -1.0, -1.0])
"""The flange pointing straight down, its x axis along world x: the plate's plane is the
world's XZ plane, parallel to the rack's walls."""


HALF_TURN_ABOUT_TOOL_Z = np.diag([-1.0, -1.0, 1.0])


def start_configuration(robot: RobotModel, position: FloatArray) -> FloatArray:
    """Joint angles with the flange at `position` in `TOOL_ROTATION`, or turned half a turn
    about the tool's axis (the disk is the same plate then): of the two, the one whose joints
    are furthest from their stops, as a fraction of their ranges.

    The first IK solution puts the wrist roll (joint 7) at 150°, 25° from its stop; carrying the
    plate across the rack turns the wrist by about 45°, so it ran into the stop, and the plate
    turned with joint 1 (13° of yaw before contact at location-3 without friction, and still
    6° at ten and a hundred times the rotational damping). The other solution starts it at
    −30°."""
    near = solve_position(robot, position)
    limits = robot.joint_limits
    span = limits.position_max_rad - limits.position_min_rad

    def margin(q: FloatArray) -> float:
        return float(
            np.min(np.minimum(q - limits.position_min_rad, limits.position_max_rad - q) / span)
        )

    turned = near.copy()
    turned[-1] = (near[-1] + math.pi + math.pi) % (2 * math.pi) - math.pi  # half a turn on
    candidates = [
        solve_pose(robot, position, TOOL_ROTATION, near),
        solve_pose(robot, position, TOOL_ROTATION @ HALF_TURN_ABOUT_TOOL_Z, turned),
    ]
    return max(candidates, key=margin)


@dataclass
class RunRecord:
    location: str
    controller: str
    seed: int
    result: RunResult
    contact_force_N: FloatArray
    plate_center_m: FloatArray
    plate_bottom_z_m: float
    nominal_m: FloatArray
    plate_normal: FloatArray
    plate_yaw_deg: FloatArray
    """The plate's yaw after each tick (`plate_yaw_deg`)."""
    impact_normal: FloatArray | None
    """The normal of the first plate–rack contact, world frame (None: no contact)."""


def _plate_and_rack_geoms(model: Any) -> tuple[int, set[int]]:
    plate = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "plate")
    rack_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "rack")
    rack = {g for g in range(model.ngeom) if model.geom_bodyid[g] == rack_body}
    return plate, rack


def contact_force(model: Any, data: Any, plate: int, rack: set[int]) -> FloatArray:
    """The total contact force between the plate and the rack, world frame [N]."""
    total = np.zeros(3)
    wrench = np.zeros(6)
    for index in range(data.ncon):
        contact = data.contact[index]
        pair = {int(contact.geom1), int(contact.geom2)}
        if plate not in pair or not (pair - {plate}) & rack:
            continue
        mujoco.mj_contactForce(model, data, index, wrench)
        # The wrench is in the contact frame (rows of contact.frame): turn it into the world.
        total += contact.frame.reshape(3, 3).T @ wrench[:3]
    return total


def plate_yaw_deg(plate_normal: FloatArray) -> float:
    """The angle between the plate's plane and the walls [°]: the walls' normal is world y, and
    yaw turns the disk's rim across a slot."""
    return math.degrees(math.atan2(abs(plate_normal[0]), abs(plate_normal[1])))


def impact_direction(normal: FloatArray | None) -> str | None:
    """ "above" when the first contact pushed the plate more up than sideways (a wall's top, the
    base), "side" otherwise (a wall's face); None without contact."""
    if normal is None:
        return None
    return "above" if abs(normal[2]) >= math.hypot(normal[0], normal[1]) else "side"


def start_position(seed: int | None) -> FloatArray:
    """The flange's start of run `seed`: drawn in the start region (None: its centre) [m]."""
    center = np.asarray(START_CENTER_M)
    if seed is None:
        return center
    rng = np.random.default_rng(seed)
    return center + rng.uniform(-1.0, 1.0, 3) * np.asarray(START_HALF_RANGE_M)


def run_one(
    location: Location,
    controller: str,
    seed: int,
    seconds: float,
    robot: RobotModel,
    scene: Path,
    joint_friction: JointFriction | None = FRICTION_SETTINGS["paper-ratio"],
    approach_rate: float = APPROACH_RATE_PER_S,
    ds: str = DEFAULT_DS,
    gains: Gains = Gains(),
) -> RunRecord:
    """One execution of `controller` with `gains` from a seeded start in the start region with
    the DS of kind `ds` (the hand-shaped one with the gain `approach_rate` [1/s]), on an arm
    with `joint_friction` (None: without friction)."""
    q0 = start_configuration(robot, start_position(seed))
    spec = task(location, controller, q0, gains, approach_rate=approach_rate, ds=ds)
    backend = MujocoBackend(scene, joint_friction=joint_friction)
    plate, rack = _plate_and_rack_geoms(backend.model)
    ticks = round(seconds / backend.period_s)
    forces = np.zeros(ticks)
    yaws = np.zeros(ticks)
    impact_normal: list[FloatArray] = []

    def observe(k: int) -> None:
        force = contact_force(backend.model, backend.data, plate, rack)
        forces[k] = float(np.linalg.norm(force))
        if forces[k] > 1e-6 and not impact_normal:
            impact_normal.append(force / forces[k])
        yaws[k] = plate_yaw_deg(backend.data.geom_xmat[plate].reshape(3, 3)[:, 2])

    result = run_lockstep(spec, PerturbationFile(), seconds, backend, robot, observe=observe)
    mujoco.mj_forward(backend.model, backend.data)
    center = backend.data.geom_xpos[plate].copy()
    normal = backend.data.geom_xmat[plate].reshape(3, 3)[:, 2]
    x0 = result.log.data["ee_position"][0]
    nominal = integrate_curve(build_task_ds(spec), x0, seconds, dt=0.01)
    return RunRecord(
        location.name,
        controller,
        seed,
        result,
        forces,
        center,
        _lowest_z(center, normal),
        nominal,
        normal.copy(),
        yaws,
        impact_normal[0] if impact_normal else None,
    )


def _lowest_z(center: FloatArray, normal: FloatArray) -> float:
    """Height of the disk's lowest point: its rim, straight below the centre within its plane."""
    down_in_plane = np.array([0.0, 0.0, -1.0]) - normal * -normal[2]
    return float(center[2] - PLATE_RADIUS_M * np.linalg.norm(down_in_plane))
