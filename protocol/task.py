"""Task files: a DS, the controller that follows it, its gains and its safety limits.

A task file is YAML or JSON of `TaskSpec`. Every number is SI; the unit is in the field name or
its description. Validation happens here, so nothing invalid reaches a controller.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from pds.protocol.contact import SURFACE_DISTANCE_TOLERANCE_M, ContactSpec
from pds.protocol.ds import (
    MAX_DS_DIMENSION,
    DSSpec,
    LPVDSSpec,
    PotentialSpec,
    SEDSSpec,
    load_ds_spec,
)
from pds.protocol.errors import SpecError, spec_error_from_validation, syntax_error_detail

TASK_FORMAT_VERSION = 1
MAX_JOINTS = 16
"""Most joints a task may give values for (torque bounds, a posture, a start configuration):
the arms pds drives have 7, and the bridge to a robot driver carries at most 16
(`bridge_wire.MAX_JOINTS`)."""

# Strict: JSON numbers only (no "1.5" strings, no booleans), never NaN or ±inf.
FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)]
Positive = Annotated[float, Field(strict=True, gt=0.0, allow_inf_nan=False)]
Vector3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Lambdas = Annotated[list[NonNegative], Field(min_length=1, max_length=MAX_DS_DIMENSION)]
"""λ_1..λ_N [N·s/m], one per direction of the DS's space, or one value for all."""
MIN_CONTACT_LAMBDA_1 = 1.0
"""The least λ_1 of a contact task [N·s/m]: its normal term is F_d/λ_1 in the DS's velocity."""
JointValues = Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_JOINTS)]


def _check_quaternion(values: list[float], name: str) -> None:
    """A usable (w, x, y, z): components bounded, norm not tiny (it is normalised when used)."""
    if max(abs(v) for v in values) > 1e6:
        raise ValueError(
            f"{name}: components must lie within ±1e6 (it is normalised), got {values}"
        )
    if float(np.linalg.norm(values)) < 1e-9:
        raise ValueError(f"{name}: must be a non-zero quaternion (w, x, y, z), got {values}")


class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class TankSpec(_Spec):
    """Virtual energy storage s of the passive-DS controller (paper eq. 7)."""

    capacity_J: Positive = Field(10.0, description="Upper bound s̄ [J]")
    initial_J: NonNegative = Field(10.0, description="Initial level s(0) [J], in [0, s̄]")
    smoothing_J: Positive | None = Field(
        None,
        description="Width δ of the smooth steps of α and β near empty and full [J]; "
        "default 0.1·s̄; at most s̄/3",
    )
    z_smoothing_relative: Positive = Field(
        0.1,
        description="Width of the smooth switch of β in z = ẋᵀf_R, relative to ‖f_R‖²: the "
        "switch completes when the velocity along f_R is this fraction of ‖f_R‖. Narrower "
        "switches chatter: the gate becomes a high-gain loop through the robot's velocity",
    )

    @model_validator(mode="after")
    def _level_within_capacity(self) -> TankSpec:
        if self.initial_J > self.capacity_J:
            raise ValueError(
                f"initial_J: must lie in [0, capacity_J] = [0, {self.capacity_J:g}] J, "
                f"got {self.initial_J:g}"
            )
        if self.smoothing_J is not None and self.smoothing_J > self.capacity_J / 3:
            raise ValueError(
                f"smoothing_J: must be at most capacity_J/3 = {self.capacity_J / 3:g} J, "
                f"got {self.smoothing_J:g}"
            )
        return self

    @property
    def band_J(self) -> float:
        """The smoothing width actually used [J]."""
        return self.smoothing_J if self.smoothing_J is not None else 0.1 * self.capacity_J


class OrientationSpec(_Spec):
    """End-effector rotation: damped (the paper's choice), optionally pulled to a target."""

    damping_Nms_per_rad: NonNegative = Field(4.0, description="Rotational damping [N·m·s/rad]")
    stiffness_Nm_per_rad: NonNegative = Field(
        0.0, description="Rotational stiffness toward target_quaternion_wxyz [N·m/rad]; 0 = none"
    )
    target_quaternion_wxyz: (
        Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)] | None
    ) = Field(None, description="Target orientation (w, x, y, z); default: the start orientation")

    @model_validator(mode="after")
    def _unit_quaternion(self) -> OrientationSpec:
        if self.target_quaternion_wxyz is not None:
            _check_quaternion(self.target_quaternion_wxyz, "target_quaternion_wxyz")
        return self


class PostureSpec(_Spec):
    """Joint posture held in the nullspace of the end-effector task (redundant arms)."""

    stiffness_Nm_per_rad: NonNegative = Field(
        0.0,
        description="Posture stiffness [N·m/rad]. Off by default: keeping a joint spring out of "
        "the task costs tank energy whenever the task moves (see docs/control.md)",
    )
    damping_Nms_per_rad: NonNegative = Field(2.0, description="Nullspace damping [N·m·s/rad]")
    target_q_rad: JointValues | None = Field(
        None, description="Posture [rad], one per joint; default: the start configuration"
    )


class WorkspaceBoxSpec(_Spec):
    """A passive virtual wall: a spring outside an axis-aligned box, in world axes."""

    min_m: Vector3
    max_m: Vector3
    stiffness_N_per_m: NonNegative = Field(2000.0, description="Wall stiffness [N/m]")

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceBoxSpec:
        for axis, (low, high) in enumerate(zip(self.min_m, self.max_m, strict=True)):
            if low >= high:
                raise ValueError(
                    f"min_m/max_m: need min < max on every axis, axis {axis} has "
                    f"min {low:g} >= max {high:g}"
                )
        return self


class JointLimitZoneSpec(_Spec):
    """A passive spring zone at each end of every joint's range, so that the arm stays off the
    hard limits: inside the zone of width w, the joint feels −k·e (e how far it is in) and
    −d·q̇. The spring's potential ½k·e² is part of the controller's storage; the damping only
    dissipates."""

    width_rad: Annotated[float, Field(strict=True, gt=0.0, le=0.5, allow_inf_nan=False)] = Field(
        0.15, description="Zone width inside each limit [rad] (0.15 rad ≈ 8.6°)"
    )
    stiffness_Nm_per_rad: NonNegative = Field(
        200.0, description="Zone stiffness [N·m/rad]; 0 turns the zone off"
    )
    damping_Nms_per_rad: NonNegative = Field(
        10.0, description="Joint damping inside the zone [N·m·s/rad]"
    )


class LimitsSpec(_Spec):
    """Safety limits enforced by every controller."""

    joint_torque_Nm: Annotated[list[Positive], Field(max_length=MAX_JOINTS)] | None = Field(
        None, description="Per-joint torque bound [N·m]; default: the robot model's limits"
    )
    torque_rate_Nm_per_s: Positive = Field(
        1000.0, description="Per-joint torque rate bound [N·m/s] (1 N·m per 1 ms tick)"
    )
    max_speed_m_per_s: Positive = Field(
        1.0, description="End-effector speed above which extra damping acts [m/s]"
    )
    overspeed_damping_Ns_per_m: NonNegative = Field(
        200.0, description="Damping added per m/s of overspeed [N·s/m]"
    )
    workspace: WorkspaceBoxSpec | None = None
    joint_limit_zone: JointLimitZoneSpec = Field(default_factory=JointLimitZoneSpec)


class GainPointSpec(_Spec):
    """One breakpoint of a gain schedule."""

    at: NonNegative = Field(description="Value of the schedule's variable here ([s] or [m])")
    lambdas_Ns_per_m: Lambdas = Field(
        description="λ_1..λ_N [N·s/m] at this point (one value for all)"
    )


class GainScheduleSpec(_Spec):
    """Gains piecewise linear in time since activation or in the distance to the attractor.

    Between breakpoints the gains are interpolated linearly; beyond the ends they are held.
    Passive by construction: an increase of λ_1 raises the storage λ_1 V_C, so each tick the
    controller moves λ_1 toward the schedule only as far as the tank can pay; the schedule
    completes once that is affordable. λ_2..λ_N only change damping and apply at once.
    """

    variable: Literal["time", "distance"] = Field(
        description="time: seconds since the task became active; distance: ‖x − x*‖ [m]"
    )
    points: Annotated[list[GainPointSpec], Field(min_length=1, max_length=64)]

    @model_validator(mode="after")
    def _increasing(self) -> GainScheduleSpec:
        ats = [p.at for p in self.points]
        if any(b <= a for a, b in itertools.pairwise(ats)):
            raise ValueError(f"points: `at` must increase strictly, got {ats}")
        sizes = {len(p.lambdas_Ns_per_m) for p in self.points}
        if len(sizes) > 1:
            raise ValueError(
                f"points: every point needs as many lambdas, got sizes {sorted(sizes)}"
            )
        return self


class PassiveDSControllerSpec(_Spec):
    """The passive-DS controller of Kronander & Billard (paper eq. 8)."""

    type: Literal["passive_ds"] = "passive_ds"
    lambdas_Ns_per_m: Lambdas = Field(
        default_factory=lambda: [20.0, 200.0, 200.0],
        description="Damping eigenvalues λ_1 (along f) … λ_N (orthogonal) [N·s/m]",
    )
    flow_speed_epsilon_m_per_s: Positive = Field(
        1e-3,
        description="Below this DS speed the damping blends smoothly to the orthogonal "
        "eigenvalues, where the direction of f is undefined [m/s]",
    )
    tank: TankSpec = Field(default_factory=TankSpec)
    schedule: GainScheduleSpec | None = Field(
        None, description="Gains over time or distance; overrides lambdas_Ns_per_m as it runs"
    )
    bypass_tank: Annotated[bool, Field(strict=True)] = Field(
        False,
        description="UNSAFE, for demonstration: apply f_R in full without the tank "
        "(β_R ≡ 1); the energy audit then shows the energy it generates",
    )

    def lambdas(self, dim: int) -> np.ndarray:
        """λ_1..λ_N as an array [N·s/m] (a single value applies to every direction)."""
        values = np.asarray(self.lambdas_Ns_per_m, dtype=float)
        return np.full(dim, values[0]) if values.size == 1 else values


class BaselineImpedanceSpec(_Spec):
    """The paper's controller B: the DS integrated open loop, tracked by impedance control.

    τ = g − D(ẋ − ẋ_d) − K(x − x_d), ẋ_d = f(x_d), x_d(0) = x(0); no inertia shaping.
    """

    type: Literal["baseline_impedance"] = "baseline_impedance"
    stiffness_N_per_m: NonNegative = Field(100.0, description="K = k·I₃ [N/m] (paper: 100)")
    damping_Ns_per_m: NonNegative = Field(
        20.0,
        description="D = d·I₃ [N·s/m]; 20 is about 0.7 of critical damping for the ~3 kg "
        "effective end-effector mass of the arm at K = 100 N/m",
    )


ControllerSpec = Annotated[
    PassiveDSControllerSpec | BaselineImpedanceSpec, Field(discriminator="type")
]


class StartSpec(_Spec):
    """Where a run starts: a joint configuration, or an end-effector position solved by IK."""

    q_rad: JointValues | None = Field(None, description="Start configuration [rad]")
    position_m: Vector3 | None = Field(
        None, description="Start end-effector position [m], reached by IK from the home posture"
    )

    @model_validator(mode="after")
    def _one_of(self) -> StartSpec:
        if self.q_rad is not None and self.position_m is not None:
            raise ValueError("start: give either q_rad or position_m, not both")
        return self


class FrameSpec(_Spec):
    """Where the DS's own coordinates sit in the world: x_world = position + R(quaternion) x_ds.

    Learned models are recorded in the frame of their setup (e.g. LASA's files); this places
    them in front of this robot. Default: the identity (the DS is in world coordinates).
    """

    position_m: Vector3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    quaternion_wxyz: Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)] = Field(
        default_factory=lambda: [1.0, 0.0, 0.0, 0.0],
        description="Orientation of the DS frame in the world (w, x, y, z)",
    )

    @model_validator(mode="after")
    def _unit_quaternion(self) -> FrameSpec:
        _check_quaternion(self.quaternion_wxyz, "quaternion_wxyz")
        return self


class TaskSpec(_Spec):
    """A task: what to do (the DS), with what controller and gains, within what limits."""

    version: Literal[1] = Field(1, description="Format version: 1")
    name: str = Field("task", min_length=1, max_length=200)
    ds: DSSpec
    ds_frame: FrameSpec | None = Field(
        None, description="Where the DS's coordinates sit in the world; default: world"
    )
    controller: ControllerSpec = Field(default_factory=PassiveDSControllerSpec)
    orientation: OrientationSpec = Field(default_factory=OrientationSpec)
    posture: PostureSpec = Field(default_factory=PostureSpec)
    limits: LimitsSpec = Field(default_factory=LimitsSpec)
    start: StartSpec = Field(default_factory=StartSpec)
    contact: ContactSpec | None = Field(
        None,
        description="A surface to move along and press on with a set force (docs/contact.md); "
        "default: none, free motion",
    )

    @field_validator("version", mode="before")
    @classmethod
    def _version_is_the_integer_one(cls, value: Any) -> Any:
        if isinstance(value, bool) or not isinstance(value, int) or value != 1:
            raise ValueError(f"expected 1, got {value!r}")
        return value

    @model_validator(mode="after")
    def _dimensions_agree(self) -> TaskSpec:
        dim = len(self.ds.attractor)
        if dim != 3:
            raise ValueError(
                f"ds: the end-effector task is 3-D position; got a {dim}-D DS (accepted: 3)"
            )
        if isinstance(self.controller, PassiveDSControllerSpec):
            lambdas = self.controller.lambdas_Ns_per_m
            if len(lambdas) not in (1, dim):
                raise ValueError(
                    f"controller.lambdas_Ns_per_m: give {dim} values (λ_1..λ_{dim}) or one "
                    f"for all, got {len(lambdas)}"
                )
            schedule = self.controller.schedule
            if schedule is not None and len(schedule.points[0].lambdas_Ns_per_m) not in (1, dim):
                raise ValueError(
                    f"controller.schedule.points: give {dim} lambdas per point or one for all"
                )
        if self.contact is not None:
            self._check_contact(self.contact)
        return self

    def world_attractor(self) -> list[float]:
        """x* in world coordinates [m] (placed by `ds_frame` when the task has one)."""
        attractor = np.asarray(self.ds.attractor, dtype=float)
        if self.ds_frame is None:
            return attractor.tolist()
        w, x, y, z = np.asarray(self.ds_frame.quaternion_wxyz) / np.linalg.norm(
            self.ds_frame.quaternion_wxyz
        )
        rotation = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        return (np.asarray(self.ds_frame.position_m) + rotation @ attractor).tolist()

    def _check_contact(self, contact: ContactSpec) -> None:
        distance = contact.surface.distance_m(self.world_attractor())
        if abs(distance) > SURFACE_DISTANCE_TOLERANCE_M:
            raise ValueError(
                f"contact.surface: expected the DS's attractor on the surface (within "
                f"{SURFACE_DISTANCE_TOLERANCE_M * 1e3:g} mm, world coordinates), got it "
                f"{distance * 1e3:.4g} mm {'above' if distance > 0 else 'beyond'} it"
            )
        controller = self.controller
        if isinstance(controller, PassiveDSControllerSpec) and not controller.bypass_tank:
            tank = controller.tank
            if tank.initial_J > tank.capacity_J - tank.band_J:
                raise ValueError(
                    f"controller.tank.initial_J: a contact task's tank must start below its top "
                    f"band, at most capacity_J − δ = {tank.capacity_J - tank.band_J:g} J (a full "
                    f"tank mutes the force at rest: Table I's β_R(0, s̄) = 0), got "
                    f"{tank.initial_J:g}"
                )
        if isinstance(controller, PassiveDSControllerSpec):
            lambda_1 = min(
                [controller.lambdas_Ns_per_m[0]]
                + (
                    [p.lambdas_Ns_per_m[0] for p in controller.schedule.points]
                    if controller.schedule is not None
                    else []
                )
            )
            if lambda_1 < MIN_CONTACT_LAMBDA_1:
                raise ValueError(
                    f"controller.lambdas_Ns_per_m: a contact task presses through λ_1 "
                    f"(f_n = F_d/λ_1): expected λ_1 ≥ {MIN_CONTACT_LAMBDA_1:g} N·s/m, got "
                    f"{lambda_1:g}"
                )


class TaskSubmission(_Spec):
    """A task as a client submits it to be stored (`POST /v1/tasks`): the task and, optionally,
    a display name. The REST API's `TaskCreate` and `TaskUpdate` are this model; the API's task
    checkers validate bodies with it, outside the API's process."""

    name: Annotated[str, Field(min_length=1, max_length=200)] | None = Field(
        None, description="Display name of the stored task; default: the spec's own name"
    )
    spec: TaskSpec = Field(description="The task, as in a task file (see docs/task-files.md)")


def read_structured_file(path: Path | str) -> Any:
    """Parse a YAML (.yaml/.yml) or JSON (.json) file; raises SpecError with the reason."""
    path = Path(path)
    if path.suffix.lower() not in (".yaml", ".yml", ".json"):
        raise SpecError(f"expected a .json, .yaml or .yml file, got suffix {path.suffix!r}", path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SpecError(f"cannot read the file ({exc.strerror})", path) from exc
    try:
        if path.suffix.lower() == ".json":
            return json.loads(text)
        return yaml.safe_load(text)
    except (yaml.YAMLError, json.JSONDecodeError) as exc:
        raise SpecError(f"not valid YAML/JSON ({syntax_error_detail(exc)})", path) from exc


def parse_task(data: Any, source: Path | str | None = None) -> TaskSpec:
    """Validate a parsed task document; raises SpecError naming the first invalid field."""
    try:
        return TaskSpec.model_validate(data)
    except ValidationError as err:
        raise spec_error_from_validation(err, data, source) from err


DS_FILE_FORMATS = ("lpvds", "seds", "pds")
_POTENTIAL_ADAPTER: TypeAdapter[Any] = TypeAdapter(PotentialSpec)


def _resolve_ds_file(data: Any, task_path: Path) -> Any:
    """Replace `ds: {file: …, format: …}` by the DS that file defines.

    Paths are relative to the task file. Formats: "lpvds" (lpvDS-lib / ds-opt parameters, with
    `layout`: column_major (MATLAB writers, default) or row_major (the Python port)), "seds"
    (LASA's ds_motion_generator SEDS files) and "pds" (this project's own DS spec, YAML/JSON).
    The file is read when the task is loaded, so what reaches a controller is self-contained.
    """
    if not isinstance(data, dict) or not isinstance(data.get("ds"), dict):
        return data
    reference = data["ds"]
    if "file" not in reference:
        return data
    unknown = set(reference) - {"file", "format", "layout", "potential"}
    if unknown:
        raise SpecError(
            f"ds: unknown field(s) {sorted(unknown)} next to 'file' "
            "(accepted: file, format, layout, potential)",
            task_path,
        )
    fmt = reference.get("format", "pds")
    if fmt not in DS_FILE_FORMATS:
        raise SpecError(
            f"ds.format: expected one of {', '.join(DS_FILE_FORMATS)}, got {fmt!r}", task_path
        )
    if "layout" in reference and fmt != "lpvds":
        raise SpecError(f"ds.layout: only applies to format lpvds, not {fmt!r}", task_path)
    if not isinstance(reference["file"], str):
        raise SpecError("ds.file: expected a path (string)", task_path)
    path = (task_path.parent / reference["file"]).resolve()
    potential = None
    if "potential" in reference:
        try:
            potential = _POTENTIAL_ADAPTER.validate_python(reference["potential"])
        except ValidationError as err:
            raise spec_error_from_validation(err, reference["potential"], task_path) from err
    spec: Any
    if fmt == "lpvds":
        layout = reference.get("layout", "column_major")
        if layout not in ("column_major", "row_major"):
            raise SpecError(
                f"ds.layout: expected column_major or row_major, got {layout!r}", task_path
            )
        spec = LPVDSSpec.from_lpvds_file(path, layout=layout, potential=potential)
    elif fmt == "seds":
        spec = SEDSSpec.from_seds_file(path, potential=potential)
    else:
        spec = load_ds_spec(path)
        if potential is not None:
            spec = spec.model_copy(update={"potential": potential})
    return {**data, "ds": spec.model_dump()}


def load_task(path: Path | str) -> TaskSpec:
    """Read and validate a task file; raises SpecError (one line) when it is invalid."""
    path = Path(path)
    return task_from_document(read_structured_file(path), path)


def task_from_document(data: Any, source: Path) -> TaskSpec:
    """Validate a parsed task document whose `ds` may name a file, relative to `source` (the
    task file's path, real or notional); raises SpecError (one line) when it is invalid."""
    return parse_task(_resolve_ds_file(data, source), source)
