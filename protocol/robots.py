"""The robots pds knows: for each, a description file and a small profile of what it lacks.

A robot is data. Its description file (MJCF or URDF) gives the kinematics, the inertias, the
joint ranges and the torque limits; pinocchio (the controller's model) and MuJoCo (the plant)
load the same file, so their dynamics agree by construction (tests/sim_backend/
test_model_agreement.py checks M, g and J to 1e-9). The profile adds what pds needs and the
file does not say: the end-effector frame, the home pose, the torque-rate limit, the joints to
lock (a gripper's fingers), and, for a URDF, the rotor inertia MuJoCo and pinocchio must both
be told. It also states the manufacturer's torque limits, which a load checks the file against.

Files are used where the package that ships them installed them, never copied into pds: the
iiwa14's MJCF is pds's own (`models/iiwa14.xml`); the Franka Panda's URDF and meshes come from
`example-robot-data`, an optional extra (`pip install 'pds[panda]'`), since its wheel is 131 MB.

The profiles live in the protocol, the one layer every other may import: the controller's
model (`pds.server.control.robot_model`), the simulator (`pds.sim_backend.mujoco_backend`), the
visualiser and the command line all name robots by them, as they name tasks by `TaskSpec`. So
this module imports neither pinocchio nor MuJoCo. docs/robots.md says how to add a robot.
"""

from __future__ import annotations

import importlib.metadata
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal


class RobotModelError(ValueError):
    """No robot of that name, or its description is not where its profile says."""


class RobotFilesMissingError(RobotModelError):
    """A robot's description comes from a package that is not installed."""


@dataclass(frozen=True)
class JointFriction:
    """Joint friction a simulated arm can be given (`MujocoBackend(joint_friction=…)`), with
    where its figures come from. The controller's model never has it: a controller does not
    know its arm's friction.

    Per joint j, opposing the joint's motion:

        τ_f,j = −F_c,j sign(q̇_j) − b_j q̇_j

    with |τ_f,j| ≤ F_c,j while the joint sticks (static friction = Coulomb friction: MuJoCo's
    `frictionloss` is one level for both, a soft constraint that lets a stuck joint creep).

    Attributes:
        coulomb_Nm: F_c, (n,) [N·m]: MuJoCo's joint `frictionloss`.
        viscous_Nms_per_rad: b, (n,) [N·m·s/rad]: MuJoCo's joint `damping`.
        source: Where the figures come from, and how they were derived from it.
    """

    coulomb_Nm: tuple[float, ...]
    viscous_Nms_per_rad: tuple[float, ...]
    source: str

    def __post_init__(self) -> None:
        if len(self.coulomb_Nm) != len(self.viscous_Nms_per_rad):
            raise ValueError(
                f"joint friction: {len(self.coulomb_Nm)} Coulomb and "
                f"{len(self.viscous_Nms_per_rad)} viscous figures (one of each per joint)"
            )
        figures = (*self.coulomb_Nm, *self.viscous_Nms_per_rad)
        if not all(math.isfinite(value) and value >= 0.0 for value in figures):
            raise ValueError(f"joint friction: figures must be finite and ≥ 0, got {figures}")


@dataclass(frozen=True)
class InteractionBounds:
    """What all of a robot's perturbation sessions together may do to it (docs/security.md,
    "Bounds per robot"): however many sessions are open, and whoever opened them.

    Attributes:
        max_force_N: The largest norm of the sum of the sessions' forces on the end effector
            [N]; a larger sum scales every session's wrench by the same factor.
        max_torque_Nm: The same for the sum of their torques [N·m].
        energy_window_s: The rolling window of the energy budgets [s].
        energy_per_window_J: The most positive work the sessions' summed wrench may do on the
            robot in any window of `energy_window_s` [J].
        identity_energy_per_window_J: The most one identity's sessions together may do in any
            such window [J] (an identity is the Zenoh user that opened them, or the API's
            REST clients).
        session_opens_per_minute: How many sessions one identity may open per minute (a token
            bucket of as many opens, refilled at that rate).
        max_session_ttl_s: The longest lifetime a session gets [s]; a longer `ttl_s` is cut.
    """

    max_force_N: float
    max_torque_Nm: float
    energy_window_s: float = 10.0
    energy_per_window_J: float = 200.0
    identity_energy_per_window_J: float = 100.0
    session_opens_per_minute: float = 12.0
    max_session_ttl_s: float = 3600.0

    def __post_init__(self) -> None:
        for name, value in self._figures().items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"interaction bounds: {name} must be finite and > 0, got {value}")
        if self.identity_energy_per_window_J > self.energy_per_window_J:
            raise ValueError(
                "interaction bounds: identity_energy_per_window_J "
                f"({self.identity_energy_per_window_J:g} J) above energy_per_window_J "
                f"({self.energy_per_window_J:g} J): one identity cannot have more than the robot"
            )

    def _figures(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    def lowered(self, **changes: float | None) -> InteractionBounds:
        """These bounds tightened (a None change keeps a bound); ValueError for one that would
        widen them, or for a name that is not a bound. An operator may tighten a robot's
        bounds, never widen them.

        The window may be changed either way, as long as every window of the robot's length
        still gets no more energy than before: a shorter window W' < W needs budgets of at most
        E / ⌈W/W'⌉ (⌈W/W'⌉ windows of W' cover one of W), a longer one budgets of at most E. An
        energy budget lowered beneath the identity's lowers the identity's with it.
        """
        figures = self._figures()
        unknown = sorted(set(changes) - set(figures))
        if unknown:
            raise ValueError(
                f"interaction bounds: no bound {unknown[0]!r}; there are: {', '.join(figures)}"
            )
        given = {name: value for name, value in changes.items() if value is not None}
        window = given.pop("energy_window_s", self.energy_window_s)
        if not (math.isfinite(window) and window > 0.0):
            raise ValueError(f"interaction bounds: energy_window_s must be > 0, got {window}")
        windows_per_robot_window = math.ceil(self.energy_window_s / window - 1e-9)
        energy_names = ("energy_per_window_J", "identity_energy_per_window_J")
        for name, value in given.items():
            ceiling = figures[name]
            if name in energy_names:
                ceiling /= windows_per_robot_window
            if not value <= ceiling:
                why = (
                    f" (a {window:g} s window: the robot's {figures[name]:g} J over "
                    f"{windows_per_robot_window} windows)"
                    if name in energy_names and windows_per_robot_window > 1
                    else ""
                )
                raise ValueError(
                    f"interaction bounds: {name} may only be lowered, to at most "
                    f"{ceiling:g}{why}; got {value:g}"
                )
        for name in energy_names:
            if name not in given and windows_per_robot_window > 1:
                given[name] = figures[name] / windows_per_robot_window
        figures.update(given, energy_window_s=window)
        if (
            "identity_energy_per_window_J" not in changes
            or changes["identity_energy_per_window_J"] is None
        ):
            figures["identity_energy_per_window_J"] = min(
                figures["identity_energy_per_window_J"], figures["energy_per_window_J"]
            )
        return InteractionBounds(**figures)


_GAZ_2019_PHI1_NM = (0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489)
"""φ_1 of each joint's identified friction model, τ_f = φ_1/(1 + e^(−φ_2 (q̇ + φ_3))) −
φ_1/(1 + e^(−φ_2 φ_3)) [N·m], in Gaz et al. (below), as their code publishes it
(github.com/marcocognetti/FrankaEmikaPandaDynModel, matlab/dyn_model_panda/get_FrictionTorque.m)."""

GAZ_2019_PANDA_FRICTION = JointFriction(
    # The model's two saturation levels, φ_1(1 − σ_0) for q̇ → +∞ and −φ_1 σ_0 for q̇ → −∞
    # (σ_0 = 1/(1 + e^(−φ_2 φ_3))), are 2 F_c = φ_1 apart about a constant offset: the
    # symmetric Coulomb level is φ_1/2. The model has no viscous term (it saturates above
    # about 0.3 rad/s), so b = 0.
    coulomb_Nm=tuple(phi / 2.0 for phi in _GAZ_2019_PHI1_NM),
    viscous_Nms_per_rad=(0.0,) * 7,
    source=(
        'C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca, "Dynamic '
        "identification of the Franka Emika Panda robot with retrieval of feasible parameters "
        'using penalty-based optimization", IEEE RA-L 4(4), 2019: the link-side friction of '
        "each joint, identified from the joint torques the arm's torque interface reports "
        "(so after its own torque loop, as a torque-commanding controller meets it); "
        "Coulomb level φ_1/2 of their sigmoid model, no viscous term"
    ),
)
"""The Franka Emika Panda's identified joint friction (Coulomb 0.15–0.64 N·m, no viscous)."""


@dataclass(frozen=True)
class RobotProfile:
    """One robot: where its description is, and what pds adds to it.

    Attributes:
        name: What `--robot-model` takes.
        summary: One line for the help and the docs.
        file_format: "mjcf" or "urdf".
        description: The description file: relative to `distribution`'s install root, or a
            resource of the `pds.sim_backend` package (which holds pds's own models) when
            `distribution` is None.
        ee_frame: The end effector: an MJCF site, or a URDF link (pinocchio's frame of that
            name; MuJoCo gets a site of the same name at the link's origin).
        home_q_rad: The home pose, (n,) [rad]: where a task without `start` begins, and the
            posture IK starts from.
        torque_limit_Nm: The manufacturer's per-joint |τ| bound, (n,) [N·m]. The file holds
            the bound the controller uses (MJCF `actuatorfrcrange`, URDF `effort`); a load
            refuses a file that differs, so a changed package cannot change it silently.
        torque_rate_limit_Nm_per_s: The manufacturer's per-joint |τ̇| bound [N·m/s], which a
            task's `limits.torque_rate_Nm_per_s` may only tighten; None: none is published, and
            the task's own (1000 N·m/s by default) applies.
        distribution: The Python distribution that installs the files; None: pds's own.
        extra: The pds extra that installs `distribution`.
        locked_joints: Joints of the file held at their zero on both sides (a URDF's gripper
            fingers): the arm keeps nq = nv = 7 and carries them as fixed payload.
        mesh_folder: For a URDF: the folder of the STL meshes MuJoCo loads, relative to the
            robot's folder (the one above the description's); MuJoCo's URDF import reads no
            COLLADA, so these are the collision meshes.
        armature_kg_m2: For a URDF, which has no element for it: the reflected rotor inertia
            of each joint, (n,) [kg m²], given to both pinocchio and MuJoCo. An MJCF file holds
            its own (`armature`).
        joint_friction: The published joint friction the simulated arm takes when asked to
            (`--joint-friction`); the description file has none. None: no figures.
        interaction: What all perturbation sessions together may do to the robot.
    """

    name: str
    summary: str
    file_format: Literal["mjcf", "urdf"]
    description: str
    ee_frame: str
    home_q_rad: tuple[float, ...]
    torque_limit_Nm: tuple[float, ...]
    torque_rate_limit_Nm_per_s: float | None
    distribution: str | None = None
    extra: str | None = None
    locked_joints: tuple[str, ...] = ()
    mesh_folder: str | None = None
    armature_kg_m2: tuple[float, ...] | None = None
    joint_friction: JointFriction | None = None
    interaction: InteractionBounds = InteractionBounds(max_force_N=100.0, max_torque_Nm=10.0)

    def description_path(self) -> Path:
        """The installed description file.

        Raises:
            RobotFilesMissingError: `distribution` is not installed.
        """
        if self.distribution is None:
            return Path(str(resources.files("pds.sim_backend") / self.description))
        try:
            installed = importlib.metadata.distribution(self.distribution)
        except importlib.metadata.PackageNotFoundError:
            raise RobotFilesMissingError(
                f"robot model {self.name!r} needs the optional extra {self.extra!r} (its files "
                f"come from the {self.distribution} package): pip install 'pds[{self.extra}]'"
            ) from None
        path = Path(str(installed.locate_file(self.description)))
        if not path.is_file():
            raise RobotModelError(
                f"robot model {self.name!r}: {self.distribution} "
                f"{installed.version} has no {self.description}"
            )
        return path

    def mesh_path(self) -> Path:
        """The installed folder of the meshes MuJoCo loads (URDF profiles only)."""
        if self.mesh_folder is None:
            raise RobotModelError(f"robot model {self.name!r} names no mesh folder")
        return self.description_path().parent.parent / self.mesh_folder

    def available(self) -> bool:
        """Whether the description file is installed."""
        try:
            self.description_path()
        except RobotModelError:
            return False
        return True


IIWA14 = RobotProfile(
    name="iiwa14",
    summary="KUKA LBR iiwa 14 R820 class arm (pds's own MJCF, sim_backend/models/iiwa14.xml)",
    file_format="mjcf",
    description="models/iiwa14.xml",
    ee_frame="ee",
    # A comfortable elbow-up configuration, the flange pointing down at (0.621, 0, 0.451) m.
    home_q_rad=(0.0, 0.6, 0.0, -1.3, 0.0, 1.2, 0.0),
    # The KUKA LBR iiwa 14 R820 datasheet; KUKA publishes no torque-rate limit.
    torque_limit_Nm=(320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0),
    torque_rate_limit_Nm_per_s=None,
    # No identified friction of the LWR 4+ or the iiwa is published with every joint's figures
    # (docs/robots.md, "Joint friction"): the closest published arm's, the Panda's, unscaled.
    joint_friction=GAZ_2019_PANDA_FRICTION,
    # 140 N: ISO/TS 15066's quasi-static contact limit for the hand and fingers, the lowest
    # of the body regions a person pushes an arm with; 30 N·m, a tenth of the base joints'.
    interaction=InteractionBounds(max_force_N=140.0, max_torque_Nm=30.0),
)

PANDA = RobotProfile(
    name="panda",
    summary="Franka Emika Panda with its hand (example-robot-data's URDF; extra 'panda')",
    file_format="urdf",
    # example-robot-data 6.0.0 (upstream frankaemika/franka_ros franka_description): inertial
    # parameters from Gaz et al., "Dynamic identification of the Franka Emika Panda robot with
    # retrieval of feasible parameters using penalty-based optimization", IEEE RA-L 4(4), 2019.
    description="cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf",
    distribution="example-robot-data",
    extra="panda",
    # Franka's TCP of the Franka Hand (0.1034 m past the hand's flange, the package SRDF's
    # end_effector link).
    ee_frame="panda_hand_tcp",
    # Franka's "ready" pose (franka_ros, and the package SRDF's "default" group state).
    home_q_rad=(0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4),
    # Franka's "Robot and interface specifications" (FCI documentation): τ_max and τ̇_max.
    torque_limit_Nm=(87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0),
    torque_rate_limit_Nm_per_s=1000.0,
    locked_joints=("panda_finger_joint1", "panda_finger_joint2"),
    mesh_folder="meshes/collision",
    # Franka publishes no rotor inertia, and the URDF has none: zero on both sides, so the
    # plant is the published model as it stands (docs/robots.md).
    armature_kg_m2=(0.0,) * 7,
    joint_friction=GAZ_2019_PANDA_FRICTION,
    # A lighter arm (3 kg payload, 12 N·m wrist joints) than the iiwa: 100 N, 10 N·m, and half
    # its energy per window.
    interaction=InteractionBounds(
        max_force_N=100.0,
        max_torque_Nm=10.0,
        energy_per_window_J=100.0,
        identity_energy_per_window_J=50.0,
    ),
)

ROBOTS: dict[str, RobotProfile] = {profile.name: profile for profile in (IIWA14, PANDA)}
"""Every robot by its name; the first is the default."""

DEFAULT_ROBOT = IIWA14.name


def robot_profile(name: str) -> RobotProfile:
    """The profile called `name`.

    Raises:
        RobotModelError: No robot of that name (the message lists those there are).
    """
    try:
        return ROBOTS[name]
    except KeyError:
        raise RobotModelError(f"no robot model {name!r}; there are: {', '.join(ROBOTS)}") from None


def urdf_with_locked_joints(path: Path, locked_joints: tuple[str, ...]) -> ET.Element:
    """The URDF at `path` as an element tree, its `locked_joints` made fixed joints.

    A fixed joint holds its child where the moving joint's zero would: pinocchio then merges
    the child's inertia into its parent, and MuJoCo welds its body to the parent's; both load
    this same tree, edited in memory (the installed file is left as it is).

    Raises:
        RobotModelError: A locked joint is not in the file.
    """
    root = ET.parse(path).getroot()
    joints = {joint.get("name"): joint for joint in root.iter("joint")}
    for name in locked_joints:
        if name not in joints:
            raise RobotModelError(f"{path}: no joint {name!r} to lock (joints: {list(joints)})")
        joint = joints[name]
        joint.set("type", "fixed")
        for motion in ("axis", "limit", "mimic", "dynamics", "safety_controller"):
            for child in joint.findall(motion):
                joint.remove(child)
    return root
