"""MuJoCo simulation of the arm behind the `Backend` seam.

Dynamics simulated (n joints, no actuators):

    M(q) q̈ + c(q, q̇) + g(q) = τ_c + τ_e + τ_lim + τ_f

with τ_c the controller's torque [Nm] written by `write_torques` (virtual forces included, as
the controller adds them), τ_e = J_ee(q_k)ᵀ w the joint torque of the disturbance wrench
w = [f; m] [N, Nm] set by `apply_disturbance_wrench` (world axes, acting at the end-effector site),
τ_lim MuJoCo's joint-limit constraint force, which is zero inside the joint ranges, and τ_f the
joint friction: none in the packaged models, a profile's published figures with
`joint_friction` (MuJoCo's joint `damping` and `frictionloss`, a soft constraint).

Friction is metered, not assumed: after each step the backend reads the simulator's own
friction forces (`qfrc_damper`, and the friction-loss rows of `efc_force`) and reports their
mean over the step, ½ (τ_f,start + τ_f,end), with the next state (`JointState.friction_torque`),
so that its work over the step is τ̄_fᵀ(q_{k+1} − q_k). After an RK4 step MuJoCo's force fields
hold its last stage's evaluation, at the step's predicted end; "start" is the previous step's.
Measured against the simulator's own energy (docs/energy-audit.md, "Joint friction"), this
trapezoid meters the work to a few 1e-6 of it, where one end alone misses by 1e-4.

Contacts between the arm (or what it holds) and its surroundings are metered as work, and the
audit books it as a port's: the surroundings are an environment the controller touches, like a
hand. Over every step with a contact at either end, the work is the simulator's own energy
balance, Δ(T + V_g) − (τ_c + τ_e)·Δq − (the friction's work), by MuJoCo's energies on scratch
data (docs/energy-audit.md, "Contacts"). The trapezoid of the contacts' joint torque J_cᵀ f_c
at a step's two ends, which meters the friction, fails here: over the step in which a contact
begins the force rises from nothing at RK4 stages the backend cannot see (it missed by 1e-2 J
at a 150 N impact, of either sign), and a tool sliding on a surface with friction makes
contact and leaves it every few steps (MuJoCo's soft contact trades the normal residual against
the friction's), where it missed by 11 mJ over 10 s of polishing. The balance also holds the
integrator's own error over those steps, which is 1e-8 J per step in free motion. MuJoCo's
joint-limit rows are neither (`constraint_torque`).

Both τ_c and τ_e are held constant over a step (zero-order hold) and go to `qfrc_applied`; τ_e is
evaluated at the configuration q_k the step starts from. Because it is constant over the step,
the work the wrench does in step k is exactly τ_e · (q_{k+1} − q_k) [J], which is what the energy
audit books; holding the Cartesian wrench itself constant would instead make that work depend on
the path inside the step.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from pds.protocol.robots import (
    JointFriction,
    RobotModelError,
    RobotProfile,
    robot_profile,
    urdf_with_locked_joints,
)

# Relative on purpose: mypy checks this tree as `sim_backend.*` (it cannot follow the editable
# install's `pds.*` import hook), while at run time the package is `pds.sim_backend`.
from pds.sim_backend.backend import (
    AuditKinematics,
    Backend,
    DisturbancePort,
    FloatArray,
    JointState,
)
from pds.sim_backend.contact_sensing import arm_geoms, contact_wrench
from pds.sim_backend.errors import BackendInputError, ModelLoadError, SimulationDivergedError
from pds.sim_backend.scenes import add_scene

DEFAULT_MODEL_PATH: Path = Path(str(resources.files("pds.sim_backend") / "models" / "iiwa14.xml"))
"""The packaged iiwa14 MJCF model (must be a real file: MuJoCo reads paths)."""

URDF_TIMESTEP_S = 1e-3
"""The control period of a robot described by a URDF, which cannot say it: the packaged MJCF's."""
_ROBOT_CONTYPE, _ROBOT_CONAFFINITY = 2, 1
"""As the packaged MJCF's geoms: two robot geoms never collide ((2 & 1) == 0 both ways), while
a default floor (1, 1) still touches them."""

_WRENCH_SIZE = 6
_CONTACT_ROW_TYPES = np.array(
    [
        mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS,
        mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL,
        mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC,
    ],
    dtype=int,
)

STICTION_IMPEDANCE = 0.999
"""The impedance d of the friction-loss constraints a `joint_friction` gives (their `solimp`
d_min = d_max). MuJoCo's friction loss is a soft constraint: a joint held below its Coulomb
level still creeps, at an acceleration (1 − d) times its unconstrained one, damped by the
constraint. At MuJoCo's default d = 0.9 the plate-insertion arm, pulled at a third of its
breakaway torque, crept 0.36 mm in 2 s, enough to pass for a start; at 0.999, 0.004 mm."""


_CONTACT_AFTERGLOW_STEPS = 50
"""How many steps after the last one that ended in contact the energy balance still meters the
contacts: a tool sliding with friction can touch inside a step (at its middle RK4 stages) and
leave it by the step's end, so a step that ends without contact may still have had one. 50 ms
holds the integrator's own error (1e-8 J per step in free motion) as the contacts'."""
_FLOAT64 = np.dtype(np.float64)
_NO_WRENCH = np.zeros(6)
_NO_WRENCH.flags.writeable = False  # what every tick without contact senses, shared


def _as_vector(value: object, size: int, what: str) -> FloatArray:
    """`value` as a float64 vector of length `size`, or a `BackendInputError` naming `what`."""
    if (
        type(value) is np.ndarray
        and value.dtype is _FLOAT64
        and value.shape == (size,)
        and math.isfinite(sum(value.tolist()))
    ):
        # What the 1 kHz loop passes, at a third of the cost of the checks below: a sum of
        # Python floats is finite only if every entry is, and raises no floating-point warning
        # (finite entries whose sum overflows take the checks below, which pass them).
        return value
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BackendInputError(f"{what}: not convertible to a float vector ({exc})") from exc
    if arr.shape != (size,):
        raise BackendInputError(f"{what}: expected shape ({size},), got {arr.shape}")
    finite = np.isfinite(arr)
    if np.count_nonzero(finite) != size:  # cheaper than finite.all() in the 1 kHz loop
        bad = np.flatnonzero(~finite).tolist()
        raise BackendInputError(f"{what}: non-finite entries at indices {bad}: {arr[bad]}")
    return arr


def robot_mjmodel(profile: RobotProfile, scene: str = "none") -> mujoco.MjModel:
    """The profile's robot as MuJoCo simulates it, compiled in memory from its description,
    in `scene` (`scenes.SCENES`: what surrounds the arm).

    An MJCF file is loaded as it is. A URDF gets what it cannot say, as the packaged MJCF has
    it: the RK4 integrator at `URDF_TIMESTEP_S`, zero joint damping and friction (the
    controller supplies all damping, and the plant must equal the controller's model, which
    ignores a URDF's `<dynamics>`), the profile's armature, robot geoms that never collide with
    each other, and a site at the end-effector link. Its locked joints are fixed as pinocchio's
    are (`robots.urdf_with_locked_joints`), and the STL meshes are read from the installed
    package: MuJoCo's URDF import drops the COLLADA visuals (`discardvisual`) and finds the
    collision meshes by file name (`strippath`) in the profile's mesh folder.

    Raises:
        RobotModelError: The files are not installed (`RobotFilesMissingError` names the
            extra that installs them).
        ModelLoadError: MuJoCo cannot load or compile them.
    """
    path = profile.description_path()
    try:
        if profile.file_format == "mjcf":
            mjcf = mujoco.MjSpec.from_file(str(path))
            add_scene(mjcf, scene, profile.ee_frame)
            return mjcf.compile()
        root = urdf_with_locked_joints(path, profile.locked_joints)
        extension = ET.SubElement(root, "mujoco")
        ET.SubElement(
            extension,
            "compiler",
            meshdir=str(profile.mesh_path()),
            strippath="true",
            discardvisual="true",
            # Keep the bodies of fixed joints: the end-effector link carries the site.
            fusestatic="false",
        )
        spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))
    except ValueError as exc:
        raise ModelLoadError(f"cannot load robot model {profile.name!r} ({path}): {exc}") from exc
    spec.option.timestep = URDF_TIMESTEP_S
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    armature = profile.armature_kg_m2 or (0.0,) * len(spec.joints)
    if len(armature) != len(spec.joints):
        raise ModelLoadError(
            f"robot model {profile.name!r}: {len(armature)} armature values for "
            f"{len(spec.joints)} joints"
        )
    for joint, rotor in zip(spec.joints, armature, strict=True):
        joint.damping = np.zeros_like(joint.damping)
        joint.frictionloss = 0.0
        joint.armature = rotor
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = _ROBOT_CONTYPE, _ROBOT_CONAFFINITY
    ee_body = spec.body(profile.ee_frame)
    if ee_body is None:
        raise ModelLoadError(f"{path}: no link named {profile.ee_frame!r} for the end effector")
    ee_body.add_site(name=profile.ee_frame)
    try:
        add_scene(spec, scene, profile.ee_frame)
        return spec.compile()
    except ValueError as exc:
        raise ModelLoadError(f"cannot compile robot model {profile.name!r}: {exc}") from exc


def profile_friction(profile: RobotProfile) -> JointFriction:
    """The profile's published joint friction.

    Raises:
        RobotModelError: The profile has none.
    """
    if profile.joint_friction is None:
        raise RobotModelError(f"robot model {profile.name!r} has no joint friction figures")
    return profile.joint_friction


class MujocoBackend(Backend, DisturbancePort):
    """The arm simulated by MuJoCo, one `mj_step` per control period.

    The control period is the model's `timestep` [s]; the model's integrator (RK4 in the packaged
    file) is used unchanged. Not thread-safe: one control loop owns an instance.

    Args:
        model_path: MJCF file of the arm, or a compiled model (`robot_mjmodel`'s); only
            hinge/slide joints are supported (nq = nv).
        ee_site: Name of the end-effector site where external wrenches act.
        model_name: The robot model's name, which the controller's status reports; default:
            the file's name without its suffix. A compiled model needs one.
        joint_friction: Joint friction to give the arm (its figures become the model's
            `frictionloss` and `damping`, its stiction `STICTION_IMPEDANCE`; a compiled model
            is changed in place); None: the
            model's own (none in the packaged ones). Whatever friction the model has is
            metered (`friction_torque`).

    Raises:
        ModelLoadError: The file cannot be loaded, has ball/free joints, lacks `ee_site`, has
            friction on a tendon (which is not metered), or `joint_friction` has figures for
            another number of joints.
        ValueError: A compiled model without `model_name`.
    """

    def __init__(
        self,
        model_path: Path | str | mujoco.MjModel = DEFAULT_MODEL_PATH,
        ee_site: str = "ee",
        model_name: str | None = None,
        joint_friction: JointFriction | None = None,
    ) -> None:
        if isinstance(model_path, mujoco.MjModel):
            if model_name is None:
                raise ValueError("MujocoBackend: a compiled model needs its model_name")
            model, source = model_path, f"the compiled model {model_name!r}"
        else:
            model_name = model_name or Path(model_path).stem
            source = str(model_path)
            if not Path(model_path).is_file():
                raise ModelLoadError(f"MJCF model file not found: {source}")
            try:
                model = mujoco.MjModel.from_xml_path(source)
            except ValueError as exc:
                raise ModelLoadError(f"cannot load MJCF model {source}: {exc}") from exc
        if model.nq != model.nv:
            raise ModelLoadError(
                f"{source}: nq={model.nq} != nv={model.nv}; only hinge/slide joints are supported"
            )
        site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, ee_site)
        if site_id < 0:
            names = [model.site(i).name for i in range(model.nsite)]
            raise ModelLoadError(f"{source}: no site named {ee_site!r} (sites: {names})")
        if joint_friction is not None:
            if len(joint_friction.coulomb_Nm) != model.nv:
                raise ModelLoadError(
                    f"{source}: joint friction for {len(joint_friction.coulomb_Nm)} joints, the "
                    f"model has {model.nv}"
                )
            model.dof_frictionloss[:] = joint_friction.coulomb_Nm
            model.dof_damping[:] = joint_friction.viscous_Nms_per_rad
            model.dof_solimp[:, :2] = STICTION_IMPEDANCE
        if model.ntendon and model.tendon_frictionloss.any():
            raise ModelLoadError(f"{source}: friction on a tendon is not metered; remove it")
        autoreset = getattr(mujoco.mjtDisableBit, "mjDSBL_AUTORESET", None)
        if autoreset is not None:
            # MuJoCo otherwise resets to qpos0 on a bad state and only records a warning; a
            # silent teleport would corrupt the energy audit, so divergence must surface as an
            # error (checked after every step).
            model.opt.disableflags |= int(autoreset)

        self._model = model
        self._model_name = model_name
        self._data = mujoco.MjData(model)
        self._site_id = site_id
        self._n = int(model.nv)
        self._lower = model.jnt_range[:, 0].copy()
        self._upper = model.jnt_range[:, 1].copy()
        self._limited = model.jnt_limited.astype(bool)
        self._joint_names = [model.joint(i).name for i in range(model.njnt)]
        self._tau_cmd = np.zeros(self._n)
        self._wrench = np.zeros(_WRENCH_SIZE)
        self._wrench_is_zero = True  # most ticks have no external force: skip the Jacobian
        self._tau_ext = np.zeros(self._n)
        self._last_step_disturbance: FloatArray | None = None
        self._m_dq = np.zeros(self._n)
        # Friction metering: the joints with a friction-loss row (MuJoCo lays those rows out in
        # dof order, after the equality rows), and the friction force at the last evaluation.
        self._friction_dofs = np.flatnonzero(model.dof_frictionloss > 0.0)
        self._damped = bool(
            model.dof_damping.any() or (model.ntendon and model.tendon_damping.any())
        )
        self._meters_friction = bool(self._friction_dofs.size or self._damped)
        # The common case, Coulomb friction on every joint and no damping, reads one slice.
        self._friction_is_the_rows = not self._damped and self._friction_dofs.size == self._n
        self._friction_end = np.zeros(self._n)
        self._friction_start_known = False
        self._last_step_friction: FloatArray | None = None
        # Contact metering: whether a contact touched the arm at the last evaluation, the work
        # the contacts did over the last step (None: nothing touched the arm), the state a step
        # starts from and, when the last step computed it, the mechanical energy it ended with
        # (the next step's start: each energy is computed once).
        self._touching = False
        self._steps_since_contact = _CONTACT_AFTERGLOW_STEPS
        self._last_step_contact_work: float | None = None
        self._end_energy: float | None = None
        self._q_start = np.zeros(model.nq)
        self._dq_start = np.zeros(model.nv)
        self._energy_data = mujoco.MjData(model)
        self._energy_m_dq = np.zeros(model.nv)
        # Force sensing: the arm's geoms, and the contacts' wrench on it after the last step.
        self._on_arm = arm_geoms(model, int(model.jnt_bodyid[0]))
        self._sensed_wrench = _NO_WRENCH
        self._jacp = np.zeros((3, self._n))
        self._jacr = np.zeros((3, self._n))
        mujoco.mj_forward(model, self._data)

    @classmethod
    def for_robot(
        cls, name: str, joint_friction: bool = False, scene: str = "none"
    ) -> MujocoBackend:
        """The robot called `name` in `pds.protocol.robots`, simulated in `scene`
        (`scenes.SCENES`); with `joint_friction`, with its profile's published joint friction.

        Raises:
            RobotModelError: No such robot, its files are not installed, or `joint_friction`
                and its profile has no friction figures.
            ModelLoadError: MuJoCo cannot load them.
        """
        profile = robot_profile(name)
        return cls(
            robot_mjmodel(profile, scene),
            profile.ee_frame,
            profile.name,
            profile_friction(profile) if joint_friction else None,
        )

    # ------------------------------------------------------------------ Backend interface

    @property
    def dof(self) -> int:
        """Number of joints n."""
        return self._n

    @property
    def model_name(self) -> str:
        """The model file's name without its suffix (e.g. "iiwa14")."""
        return self._model_name

    @property
    def period_s(self) -> float:
        """Control period = MuJoCo timestep [s]."""
        return float(self._model.opt.timestep)

    def reset(self, q: FloatArray, dq: FloatArray | None = None) -> None:
        """Place the arm at `q` [rad] with velocity `dq` [rad/s] (default 0), time 0.

        The commanded torque and the external wrench are cleared too: a reset starts a new
        episode, and a stale command or push must not act on it.

        Raises:
            BackendInputError: Wrong shape, non-finite entries, or `q` outside a joint range.
        """
        q_arr = _as_vector(q, self._n, "reset: q")
        dq_arr = np.zeros(self._n) if dq is None else _as_vector(dq, self._n, "reset: dq")
        outside = self._limited & ((q_arr < self._lower) | (q_arr > self._upper))
        if outside.any():
            parts = [
                f"q[{i}]={q_arr[i]:.6g} rad not in {self._joint_names[i]} range "
                f"[{self._lower[i]:.6g}, {self._upper[i]:.6g}]"
                for i in np.flatnonzero(outside)
            ]
            raise BackendInputError("reset: " + "; ".join(parts))
        data = self._data
        mujoco.mj_resetData(self._model, data)
        data.qpos[:] = q_arr
        data.qvel[:] = dq_arr
        self._tau_cmd[:] = 0.0
        self._wrench[:] = 0.0
        self._wrench_is_zero = True
        self._tau_ext[:] = 0.0
        self._last_step_disturbance = None
        self._last_step_friction = None
        # The evaluation at the reset is under no torque: the first step meters its own end.
        self._friction_start_known = False
        # The contacts' too: a step that starts in contact after a reset is metered as one in
        # which contact begins (their force depends on the torque applied).
        self._last_step_contact_work = None
        self._touching = False
        self._steps_since_contact = _CONTACT_AFTERGLOW_STEPS
        self._end_energy = None
        self._sensed_wrench = _NO_WRENCH
        mujoco.mj_forward(self._model, data)

    def read_state(self) -> JointState:
        """Time [s], q [rad] and q̇ [rad/s] now, as copies, and the disturbance's, the
        friction's and the contacts' joint torques over the last step (None where there was
        none)."""
        data = self._data
        # tuple.__new__(T, values): the NamedTuple T(*values) at 40 % of the cost of calling T
        # (whose __new__ is a Python function); once a tick, or more.
        return tuple.__new__(
            JointState,
            (
                float(data.time),
                data.qpos.copy(),
                data.qvel.copy(),
                self._last_step_disturbance,
                self._last_step_friction,
                self._last_step_contact_work,
                self._sensed_wrench,
            ),
        )

    def write_torques(self, tau: FloatArray) -> None:
        """Hold controller torque τ_c [Nm], shape (n,), for the coming steps.

        Not clamped to the torque limits: saturation is the controller's job, and clamping here
        would make the applied torque differ from the one the controller books.

        Raises:
            BackendInputError: Wrong shape or non-finite entries.
        """
        self._tau_cmd[:] = _as_vector(tau, self._n, "write_torques: tau")

    def apply_disturbance_wrench(self, wrench_world: FloatArray) -> None:
        """Hold wrench w = [fx, fy, fz, mx, my, mz] [N, Nm], world axes, at the ee site point.

        Raises:
            BackendInputError: Wrong shape or non-finite entries.
        """
        self._wrench[:] = _as_vector(wrench_world, _WRENCH_SIZE, "apply_disturbance_wrench: wrench")
        self._wrench_is_zero = not np.count_nonzero(self._wrench)
        self._update_external_torque()

    def disturbance_joint_torque(self) -> FloatArray:
        """τ_e = J_ee(q)ᵀ w [Nm] for the coming step, J_ee = [J_p; J_r] at the site (copy)."""
        return self._tau_ext.copy()

    def step(self) -> None:
        """Advance one timestep with τ_c + τ_e in `qfrc_applied`, then refresh τ_e at the new q.

        Raises:
            SimulationDivergedError: The new state is not finite.
        """
        model, data = self._model, self._data
        np.add(self._tau_cmd, self._tau_ext, out=data.qfrc_applied)
        self._last_step_disturbance = None if self._wrench_is_zero else self._tau_ext.copy()
        self._q_start[:] = data.qpos
        self._dq_start[:] = data.qvel
        mujoco.mj_step(model, data)
        # A sum is NaN/inf iff some entry is (or it overflows, which is divergence anyway); this
        # is cheaper than two isfinite().all() passes in a 1 kHz loop. The sums of the entries as
        # Python floats first, at a third of the cost of numpy's, which decide when they are not
        # finite.
        qpos, qvel = data.qpos, data.qvel
        if not math.isfinite(sum(qpos.tolist()) + sum(qvel.tolist())) and not math.isfinite(
            float(qpos.sum() + qvel.sum())
        ):
            raise SimulationDivergedError(
                f"state not finite at t={data.time:.6f} s: q={data.qpos}, dq={data.qvel}"
            )
        if self._meters_friction:
            self._meter_friction()
        if data.ncon or self._steps_since_contact < _CONTACT_AFTERGLOW_STEPS:
            self._meter_contacts()
        else:  # no contact at either end: the common case
            self._last_step_contact_work = None
            self._end_energy = None
        # mj_step leaves positions-dependent quantities at the start-of-step state; recompute
        # the kinematics at q_{k+1} so the site Jacobian and `ee_position` are current.
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        self._sensed_wrench = (
            contact_wrench(model, data, self._on_arm, data.site_xpos[self._site_id])
            if data.ncon
            else _NO_WRENCH
        )
        if not self._wrench_is_zero:  # else τ_e is zero already
            self._update_external_torque()

    # ------------------------------------------------------------------ extras for tests/tools

    @property
    def model(self) -> mujoco.MjModel:
        """The underlying `MjModel` (mutate with care: the backend caches joint ranges)."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The underlying `MjData`; position-dependent fields are current after every call."""
        return self._data

    def audit_kinematics(self, q: FloatArray, dq: FloatArray | None = None) -> AuditKinematics:
        """[J_p; J_r] at the end-effector site, g(q) (MuJoCo's bias force at rest), ½ q̇ᵀ M q̇
        (its CRBA, armature included) and the gravity potential for each row of `q` (k, n)
        [rad] and `dq` (k, n) [rad/s], computed on a scratch `MjData`: the simulation's state is
        untouched."""
        model = self._model
        scratch = mujoco.MjData(model)
        rows = np.atleast_2d(np.asarray(q, dtype=float))
        velocities = None if dq is None else np.atleast_2d(np.asarray(dq, dtype=float))
        ticks = rows.shape[0]
        jacobians = np.empty((ticks, 6, self._n))
        gravity = np.empty((ticks, self._n))
        kinetic = np.full(ticks, np.nan)
        potential = np.empty(ticks)
        momentum = np.empty(self._n)
        for k, positions in enumerate(rows):
            scratch.qpos[:] = positions
            scratch.qvel[:] = 0.0
            mujoco.mj_kinematics(model, scratch)
            mujoco.mj_comPos(model, scratch)
            mujoco.mj_comVel(model, scratch)
            mujoco.mj_jacSite(model, scratch, jacobians[k, :3], jacobians[k, 3:], self._site_id)
            mujoco.mj_rne(model, scratch, 0, gravity[k])
            mujoco.mj_energyPos(model, scratch)
            potential[k] = scratch.energy[0]
            if velocities is not None:
                mujoco.mj_crb(model, scratch)
                mujoco.mj_mulM(model, scratch, momentum, velocities[k])
                kinetic[k] = 0.5 * float(velocities[k] @ momentum)
        return AuditKinematics(
            jacobians, gravity, model.jnt_range[: self._n].copy(), kinetic, potential
        )

    def constraint_torque(self) -> FloatArray:
        """MuJoCo's constraint force in joint space (`qfrc_constraint`) as its last step computed
        it, without the joint friction (`friction_torque` meters that) and the contacts
        (`contact_work_J`): the joint limits' [N m]. With the RK4 integrator it is the step's
        last stage, so its work over the step is an estimate."""
        torque = self._data.qfrc_constraint[: self._n].copy()
        if self._friction_dofs.size:
            torque[self._friction_dofs] -= self._friction_loss_rows()
        if self._touching:
            model, data = self._model, self._data
            rows = np.where(np.isin(data.efc_type, _CONTACT_ROW_TYPES), data.efc_force, 0.0)
            contacts = np.zeros(model.nv)
            mujoco.mj_mulJacTVec(model, data, contacts, rows)
            torque -= contacts[: self._n]
        return torque

    def friction_torque(self) -> FloatArray | None:
        """The joint friction's mean torque over the last step, ½ (τ_f at its start + τ_f at
        its end), by the simulator's own friction forces [N m], so that its work over the
        step is this · Δq; None when the model has no friction (or before the first step)."""
        return self._last_step_friction

    def _friction_loss_rows(self) -> FloatArray:
        """The friction-loss constraint forces of `_friction_dofs`, in their order [N m]: a
        dof's friction row has the unit Jacobian, so its `efc_force` is its joint torque."""
        data = self._data
        start = int(data.ne)
        return data.efc_force[start : start + self._friction_dofs.size]

    def _meter_friction(self) -> None:
        """After a step: the friction force at its end (its last RK4 stage), and its mean over
        the step with the force at its start (the previous step's end)."""
        if self._friction_is_the_rows:
            end = self._friction_loss_rows().copy()
        else:
            end = self._data.qfrc_damper[: self._n].copy()
            if self._friction_dofs.size:
                end[self._friction_dofs] += self._friction_loss_rows()
        if self._friction_start_known:
            mean = self._friction_end + end
            mean *= 0.5
        else:
            mean = end
            self._friction_start_known = True
        self._friction_end = end
        self._last_step_friction = mean

    def contact_work_J(self) -> float | None:
        """The work the arm's contacts with its surroundings did on it over the last step [J]
        (see the module's docstring for how it is metered); None when nothing touched the arm
        in the step."""
        return self._last_step_contact_work

    def _meter_contacts(self) -> None:
        """After a step (and the friction's metering): whether a contact touches the arm at its
        end (its last RK4 stage), and the contacts' work over it."""
        data = self._data
        touching = bool(data.ncon) and bool(np.isin(data.efc_type, _CONTACT_ROW_TYPES).any())
        self._steps_since_contact = 0 if touching else self._steps_since_contact + 1
        if touching or self._steps_since_contact <= _CONTACT_AFTERGLOW_STEPS:
            displacement = data.qpos[: self._n] - self._q_start[: self._n]
            self._last_step_contact_work = self._energy_balance_work(displacement)
        else:
            self._last_step_contact_work = None
            self._end_energy = None
        self._touching = touching

    def _energy_balance_work(self, displacement: FloatArray) -> float:
        """What the simulator's mechanical energy gained over the last step beyond the work of
        the applied torques and the metered friction [J]: the contacts' work."""
        data = self._data
        start = self._end_energy
        if start is None:
            start = self._mechanical_energy(self._q_start, self._dq_start)
        end = self._mechanical_energy(data.qpos, data.qvel)
        self._end_energy = end
        gained = end - start
        applied = float(data.qfrc_applied[: self._n].dot(displacement))
        friction = self._last_step_friction
        friction_work = 0.0 if friction is None else float(friction.dot(displacement))
        return gained - applied - friction_work

    def _mechanical_energy(self, q: FloatArray, dq: FloatArray) -> float:
        """T + V_g by MuJoCo at (q, q̇), on scratch data [J] (as `audit_kinematics` computes
        them)."""
        model, scratch = self._model, self._energy_data
        scratch.qpos[:] = q
        scratch.qvel[:] = dq
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        mujoco.mj_energyPos(model, scratch)
        mujoco.mj_crb(model, scratch)
        mujoco.mj_mulM(model, scratch, self._energy_m_dq, scratch.qvel)
        return 0.5 * float(scratch.qvel.dot(self._energy_m_dq)) + float(scratch.energy[0])

    def ee_position(self) -> FloatArray:
        """End-effector site position in the world frame [m], shape (3,)."""
        return self._data.site_xpos[self._site_id].copy()

    def _update_external_torque(self) -> None:
        """τ_e = J_pᵀ f + J_rᵀ m at the current kinematics (requires mj_kinematics + mj_comPos)."""
        wrench = self._wrench
        if self._wrench_is_zero:
            self._tau_ext[:] = 0.0
            return
        mujoco.mj_jacSite(self._model, self._data, self._jacp, self._jacr, self._site_id)
        self._tau_ext[:] = self._jacp.T @ wrench[:3] + self._jacr.T @ wrench[3:]
