"""Rigid-body model of the arm for the controller, built by pinocchio from the simulator's MJCF.

Loading the *same* MJCF file that MuJoCo simulates makes the controller's model and the plant
identical (tests/sim_backend/test_model_agreement.py checks it to 1e-9). The model is

    M(q) q̈ + C(q, q̇) q̇ + g(q) = τ,    M(q) = M_links(q) + diag(armature)

with armature the reflected rotor inertia of each joint [kg m²]. pinocchio's MJCF parser reads
`armature` into `model.armature`, and its CRBA adds it to the diagonal of M, as MuJoCo does.

Default packaged model: a KUKA LBR iiwa 14 R820 class arm, inertial parameters from Drake's
iiwa14 description (RobotLocomotion/drake, manipulation/models/iiwa_description/urdf/
iiwa14_no_collision.urdf), armature values estimated (see the XML's header comment). Other
robots are a URDF and a profile (`pds.sim_backend.robots`), loaded by `RobotModel.for_robot`.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from pds.protocol.robots import IIWA14, RobotProfile, robot_profile, urdf_with_locked_joints
from pds.server.control import tick_kernel

FloatArray = NDArray[np.float64]

DEFAULT_MODEL_PATH: Path = Path(str(resources.files("pds.sim_backend") / "models" / "iiwa14.xml"))
"""The packaged iiwa14 MJCF model (must be a real file: pinocchio reads paths)."""

_LOG = logging.getLogger(__name__)
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
# With the WORLD convention CRBA also leaves the joint placements and world-frame joint Jacobians
# in Data, so the frame Jacobian needs no separate kinematics pass.
_CRBA_WORLD = pin.Convention.WORLD
_CRBA_LOCAL = pin.Convention.LOCAL  # cheaper when only M(q) is wanted


class JointLimits(NamedTuple):
    """A robot's per-joint limits, as its model file and profile give them.

    Attributes:
        torque_Nm: Torque bound, (n,) [N·m].
        position_min_rad: Lower end of each joint's range, (n,) [rad].
        position_max_rad: Upper end, (n,) [rad].
        torque_rate_Nm_per_s: Bound on each joint's torque rate [N·m/s]; inf where the robot
            publishes none.
    """

    torque_Nm: FloatArray
    position_min_rad: FloatArray
    position_max_rad: FloatArray
    torque_rate_Nm_per_s: float


class RobotKinematics(NamedTuple):
    """Everything the controller needs at one (q, q̇), world frame with world-aligned axes.

    Attributes:
        position: End-effector point x, shape (3,) [m].
        rotation: End-effector orientation world_R_ee, shape (3, 3).
        jacobian: J(q) = [J_p; J_r], shape (6, n), LOCAL_WORLD_ALIGNED at the ee point, so that
            [ẋ; ω] = J q̇ [m/s, rad/s].
        twist: [ẋ; ω] = J q̇, shape (6,) [m/s, rad/s].
        linear_velocity: ẋ = J_p q̇, shape (3,) [m/s] (a view of twist).
        angular_velocity: ω = J_r q̇, shape (3,) [rad/s] (a view of twist).
        mass_matrix: M(q) incl. armature, symmetric, shape (n, n) [kg m²] (rows of prismatic
            joints in [kg]).
        mass_matrix_inverse: M(q)⁻¹, symmetric, shape (n, n): by Cholesky in the compiled tick
            kernel, or pinocchio's O(n) algorithm without it (both cheaper than a dense
            inverse).
        gravity_torque: g(q) = ∂V/∂q, shape (n,) [Nm].
    """

    position: FloatArray
    rotation: FloatArray
    jacobian: FloatArray
    twist: FloatArray
    linear_velocity: FloatArray
    angular_velocity: FloatArray
    mass_matrix: FloatArray
    mass_matrix_inverse: FloatArray
    gravity_torque: FloatArray


_FLOAT64 = np.dtype(np.float64)
_MUJOCO_DEFAULT_GRAVITY = (0.0, 0.0, -9.81)  # [m/s²], MuJoCo's value when <option> omits it


class _FileAttributes(NamedTuple):
    """Values written explicitly in an MJCF file, read to cross-check pinocchio's parser.

    Attributes:
        armature: Per joint name, `armature` [kg m²].
        force_limit: Per joint name, min(|lo|, |hi|) of `actuatorfrcrange` [Nm].
        gravity: `<option gravity>` (or MuJoCo's default) [m/s²].
    """

    armature: dict[str, float]
    force_limit: dict[str, float]
    gravity: tuple[float, float, float]


def _read_file_attributes(path: Path) -> _FileAttributes:
    """Joint `armature` / `actuatorfrcrange` and `<option gravity>` as written in the file.

    MJCF default classes are not resolved, so a joint value inherited from a `<default>` is
    simply not cross-checked.
    """
    root = ET.parse(path).getroot()
    gravity = _MUJOCO_DEFAULT_GRAVITY
    for option in root.iter("option"):
        if (text := option.get("gravity")) is not None:
            gx, gy, gz = (float(v) for v in text.split())
            gravity = (gx, gy, gz)
    armature: dict[str, float] = {}
    force_limit: dict[str, float] = {}
    for joint in root.iter("joint"):
        name = joint.get("name")
        if name is None:
            continue
        if (value := joint.get("armature")) is not None:
            armature[name] = float(value)
        if (value := joint.get("actuatorfrcrange")) is not None:
            lo, hi = (float(v) for v in value.split())
            force_limit[name] = min(abs(lo), abs(hi))
    return _FileAttributes(armature, force_limit, gravity)


def _reconcile_with_file(model: pin.Model, attributes: _FileAttributes) -> None:
    """Make `model` agree with the file where pinocchio's MJCF parser does not.

    pinocchio 4.1's parser ignores `<option gravity>` (it keeps its own default, −9.81 z), so
    gravity is always taken from the file. It does read `armature` and `actuatorfrcrange`; an
    older or future parser that dropped them would make the controller's M(q) differ silently
    from the simulator's, which breaks the energy audit, so the file wins and the discrepancy
    is logged.
    """
    model.gravity = pin.Motion(np.array(attributes.gravity), np.zeros(3))
    armature = model.armature.copy()
    effort = model.effortLimit.copy()
    for joint_id in range(1, model.njoints):
        name = model.names[joint_id]
        nv = model.joints[joint_id].nv
        idx = model.joints[joint_id].idx_v
        for values, source, label in (
            (armature, attributes.armature, "armature"),
            (effort, attributes.force_limit, "torque limit"),
        ):
            if name in source and nv == 1 and not np.isclose(values[idx], source[name]):
                _LOG.warning(
                    "pinocchio parsed %s=%g for joint %s but the file says %g; using the file",
                    label,
                    values[idx],
                    name,
                    source[name],
                )
                values[idx] = source[name]
    model.armature = armature
    model.effortLimit = effort


def _urdf_model(path: Path, profile: RobotProfile) -> pin.Model:
    """pinocchio's model of the URDF at `path`, the profile's locked joints fixed (the tree
    MuJoCo loads too) and its armature, which a URDF cannot hold."""
    root = urdf_with_locked_joints(path, profile.locked_joints)
    model = pin.buildModelFromXML(ET.tostring(root, encoding="unicode"))
    # A URDF has no gravity; MuJoCo simulates its own default, so the model says it outright.
    model.gravity = pin.Motion(np.array(_MUJOCO_DEFAULT_GRAVITY), np.zeros(3))
    if profile.armature_kg_m2 is not None:
        if len(profile.armature_kg_m2) != model.nv:
            raise ValueError(
                f"robot model {profile.name!r}: {len(profile.armature_kg_m2)} armature values "
                f"for {model.nv} joints"
            )
        model.armature = np.array(profile.armature_kg_m2, dtype=np.float64)
    return model


class RobotModel:
    """pinocchio model of a fixed-base arm loaded from its description file (MJCF or URDF).

    Not thread-safe: one `pinocchio.Data` workspace is reused by every call.

    Args:
        model_path: The description file (the one the simulator loads), in the profile's
            format.
        ee_site: Name of the end-effector frame: an MJCF `<site>` (pinocchio turns it into a
            frame) or a URDF link.
        profile: What pds adds to the file: home pose, torque-rate limit, locked joints,
            armature of a URDF, and the torque limits the file must hold. The iiwa14's by
            default, the default file's robot. `RobotModel.for_robot` takes both from a name.

    Raises:
        FileNotFoundError: `model_path` does not exist.
        ValueError: No frame named `ee_site`, or the file has no finite positive torque limits
            (`actuatorfrcrange` or `effort` on every joint) or others than the profile's, or
            nq != nv, or the profile's home pose is outside the joint ranges.
    """

    def __init__(
        self,
        model_path: Path | str = DEFAULT_MODEL_PATH,
        ee_site: str = "ee",
        profile: RobotProfile = IIWA14,
    ) -> None:
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(f"{profile.file_format.upper()} model file not found: {path}")
        if profile.file_format == "urdf":
            model = _urdf_model(path, profile)
        else:
            model = pin.buildModelFromMJCF(str(path))
        if model.nq != model.nv:
            raise ValueError(f"{path}: nq={model.nq} != nv={model.nv}; only 1-DoF joints")
        if profile.file_format == "mjcf":
            _reconcile_with_file(model, _read_file_attributes(path))
        if not model.existFrame(ee_site):
            names = [frame.name for frame in model.frames]
            raise ValueError(f"{path}: no frame named {ee_site!r} (frames: {names})")
        tau_max = np.array(model.effortLimit, dtype=np.float64)
        if not (np.all(np.isfinite(tau_max)) and np.all(tau_max > 0.0)):
            raise ValueError(f"{path}: torque limits missing or invalid: {tau_max}")
        if not np.array_equal(tau_max, profile.torque_limit_Nm):
            raise ValueError(
                f"{path}: torque limits {tau_max.tolist()} N·m differ from robot model "
                f"{profile.name!r}'s {list(profile.torque_limit_Nm)}"
            )
        home = np.array(profile.home_q_rad, dtype=np.float64)
        lower, upper = model.lowerPositionLimit, model.upperPositionLimit
        if home.shape != (model.nv,) or np.any(home < lower) or np.any(home > upper):
            raise ValueError(
                f"robot model {profile.name!r}: home pose {home.round(4).tolist()} rad is not "
                f"{model.nv} values inside the joint ranges"
            )

        self._model = model
        self._data = model.createData()
        self._ee_frame_id = int(model.getFrameId(ee_site))
        self._shape = (int(model.nv),)
        self.dof: int = int(model.nv)
        self.q_min: FloatArray = np.array(model.lowerPositionLimit, dtype=np.float64)
        self.q_max: FloatArray = np.array(model.upperPositionLimit, dtype=np.float64)
        self.tau_max: FloatArray = tau_max
        self.armature: FloatArray = np.array(model.armature, dtype=np.float64)
        self.joint_names: list[str] = [str(n) for n in list(model.names)[1:]]
        self.name: str = profile.name
        self.profile: RobotProfile = profile
        self.home_q_rad: FloatArray = home
        """The home pose [rad]: a task without `start` begins here; IK starts from it."""
        rate = profile.torque_rate_limit_Nm_per_s
        self.torque_rate_limit_Nm_per_s: float = math.inf if rate is None else rate
        # Flat indices of the strict lower / upper triangle: mirroring with one fancy-index copy
        # is ~5x faster than np.triu + transpose for a 7x7 matrix.
        lower = np.tril_indices(self.dof, -1)
        self._flat_lower = np.ravel_multi_index(lower, (self.dof, self.dof))
        self._flat_upper = np.ravel_multi_index((lower[1], lower[0]), (self.dof, self.dof))
        # pinocchio's C++ CRBA and M⁻¹ fill only the upper triangle; pinocchio 4.1's bindings
        # return both mirrored. Whether they do is a property of the bindings, not of q, so it
        # is asked once here rather than the mirror being paid on every tick.
        probe = 0.5 * (self.q_min + self.q_max) + 0.1
        mass = pin.crba(model, self._data, probe, _CRBA_WORLD)
        self._mirror_mass = not np.array_equal(mass, mass.T)
        inverse = pin.computeMinverse(model, self._data, probe)
        self._mirror_inverse = not np.array_equal(inverse, inverse.T)

    @classmethod
    def for_robot(cls, name: str) -> RobotModel:
        """The model of the robot called `name` in `pds.sim_backend.robots`.

        Raises:
            RobotModelError: No such robot, or its files are not installed
                (`RobotFilesMissingError`, which names the extra to install).
        """
        profile = robot_profile(name)
        return cls(profile.description_path(), profile.ee_frame, profile)

    @property
    def joint_limits(self) -> JointLimits:
        """Torque and torque-rate bounds and joint ranges, as the file and profile give them."""
        return JointLimits(self.tau_max, self.q_min, self.q_max, self.torque_rate_limit_Nm_per_s)

    @property
    def pin_model(self) -> pin.Model:
        """The underlying pinocchio model (read-only use)."""
        return self._model

    @property
    def ee_frame_id(self) -> int:
        """pinocchio frame index of the end-effector site."""
        return self._ee_frame_id

    def _checked(self, value: FloatArray, what: str) -> FloatArray:
        """`value` as float64 of shape (n,), or a ValueError naming `what`."""
        if type(value) is np.ndarray and value.dtype is _FLOAT64 and value.shape == self._shape:
            return value  # what every tick passes: spared np.asarray's conversion machinery
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != self._shape:
            raise ValueError(f"{what}: expected shape {self._shape}, got {arr.shape}")
        return arr

    def _mass_matrix(self, q: FloatArray, convention: pin.Convention) -> FloatArray:
        """M(q) incl. armature as a fresh symmetric array [kg m²]."""
        # pinocchio's bindings return their results by value (a fresh array each call, which
        # test_compute_returns_fresh_arrays checks), so no copy is needed here.
        mass = pin.crba(self._model, self._data, q, convention)
        if self._mirror_mass:
            self._mirror(mass)
        return mass

    def _mirror(self, upper: FloatArray) -> None:
        """Copy the upper triangle of `upper` onto its lower one."""
        flat = upper.reshape(-1)
        flat[self._flat_lower] = flat[self._flat_upper]

    def compute(self, q: FloatArray, dq: FloatArray) -> RobotKinematics:
        """Kinematics, Jacobian, M(q) and g(q) at (q [rad], q̇ [rad/s]) in one pass.

        Four pinocchio calls: CRBA (WORLD convention, which also computes the joint placements
        and world Jacobians), the ee frame placement, the ee frame Jacobian and g(q); M⁻¹ by the
        compiled tick kernel (pinocchio's, a fifth call, without it). The ee
        twist is J q̇ rather than a velocity pass, which is exact for a fixed-base chain.
        """
        shape = self._shape
        # `_checked`'s fast path in line: a call less for each argument, every tick.
        if not (type(q) is np.ndarray and q.dtype is _FLOAT64 and q.shape == shape):
            q = self._checked(q, "q")
        if not (type(dq) is np.ndarray and dq.dtype is _FLOAT64 and dq.shape == shape):
            dq = self._checked(dq, "dq")
        model, data, frame = self._model, self._data, self._ee_frame_id
        # Fresh arrays, as pinocchio's bindings return them (see _mass_matrix, whose CRBA this
        # repeats in line: a call less on the 1 kHz path).
        mass = pin.crba(model, data, q, _CRBA_WORLD)
        if self._mirror_mass:
            self._mirror(mass)
        placement = pin.updateFramePlacement(model, data, frame)
        jacobian = pin.getFrameJacobian(model, data, frame, _LWA)
        gravity = pin.computeGeneralizedGravity(model, data, q)
        products = tick_kernel.inverse_and_twist  # None: the compiled kernel is not in use
        if products is not None:
            inverse, twist = products(mass, jacobian, dq)
        else:
            inverse = pin.computeMinverse(model, data, q)
            if self._mirror_inverse:
                self._mirror(inverse)
            twist = jacobian.dot(dq)  # `dot`: the matmul ufunc's dispatch costs more here
        # The pose as views of one fresh 4 × 4 array: `homogeneous` is a copy, unlike
        # `translation` and `rotation`, views into the SE3 object that must each be copied.
        pose = placement.homogeneous
        # tuple.__new__(T, values): the NamedTuple T(*values) at 40 % of the cost of calling T,
        # whose __new__ is a Python function.
        return tuple.__new__(
            RobotKinematics,
            (
                pose[:3, 3],
                pose[:3, :3],
                jacobian,
                twist,
                twist[:3],
                twist[3:],
                mass,
                inverse,
                gravity,
            ),
        )

    def kinetic_energy(self, q: FloatArray, dq: FloatArray) -> float:
        """T = ½ q̇ᵀ M(q) q̇ [J], armature included.

        Not `pin.computeKineticEnergy`: with pinocchio 4.1 it leaves out the armature of some
        joint types (measured: joint 4, a general revolute joint about −y, is missing its rotor
        term), while the simulator's M includes every joint's.
        """
        q = self._checked(q, "q")
        dq = self._checked(dq, "dq")
        mass = self._mass_matrix(q, _CRBA_LOCAL)
        return 0.5 * float(dq @ mass @ dq)

    def gravity_potential(self, q: FloatArray) -> float:
        """V(q) = −Σ_i m_i g₀ · c_i(q) [J], so that g(q) = ∂V/∂q.

        g₀ is the file's `<option gravity>` [m/s²] and c_i link i's centre of mass [m]; the base,
        which cannot move, is excluded (a constant offset).
        """
        q = self._checked(q, "q")
        return float(pin.computePotentialEnergy(self._model, self._data, q))

    def forward_position(self, q: FloatArray) -> FloatArray:
        """End-effector point x(q) in the world frame [m], shape (3,)."""
        q = self._checked(q, "q")
        pin.forwardKinematics(self._model, self._data, q)
        placement = pin.updateFramePlacement(self._model, self._data, self._ee_frame_id)
        return np.array(placement.translation)


def quaternion_wxyz(rotation: FloatArray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix."""
    # Column-major on purpose: eigenpy 3.13 (pinocchio 4.1) converts a C-ordered 3×3 array for
    # Quaternion's matrix constructor into a heap copy it never frees, 72 bytes a call: 4.6 MB
    # a minute at 1 kHz (found with memray). An F-ordered array is mapped without a copy.
    quaternion = pin.Quaternion(np.asfortranarray(rotation))
    return (quaternion.w, quaternion.x, quaternion.y, quaternion.z)
