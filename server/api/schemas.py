"""Request and response bodies of the REST API, one family per resource.

Controller messages (`ControllerStatus`, `SessionLimits`) and tasks (`TaskSpec`) are the
protocol's own models, reused as they are so that the API and the controllers validate the
same way. Request bodies forbid unknown fields: a misspelt field is an error, not a no-op.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from pds.clients.sdk.fleet import ReceivedFrame
from pds.protocol.commands import (
    ControllerEvent,
    RobotBackendStatus,
    SessionEntry,
    SessionLabel,
    SessionLimits,
)
from pds.protocol.learning import DemonstrationSetCreate, LearningJobCreate
from pds.protocol.state_wire import ENERGY_FIELDS
from pds.protocol.task import TaskSpec, TaskSubmission
from pds.server.api.learning_store import JobState


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ZenohHealth(BaseModel):
    state: Literal["connected", "waiting"] = Field(
        description="connected: the API has joined Zenoh; waiting: a client of a router that "
        "is not reachable yet (controller routes answer 503 meanwhile)"
    )
    mode: Literal["peer", "client"] = Field(description="How the API joins Zenoh")


class Health(BaseModel):
    status: Literal["ok"] = Field("ok", description="The API process is up")
    zenoh: ZenohHealth | None = Field(None, description="The API's link to Zenoh")


# -- tasks ------------------------------------------------------------------------------------


class TaskCreate(TaskSubmission):
    """A task to store."""


class TaskUpdate(TaskSubmission):
    """A task's replacement (PUT replaces the name and the spec together)."""


class TaskPublic(BaseModel):
    id: str = Field(description="uuid4 hex")
    name: str
    spec: TaskSpec
    created_at: datetime
    updated_at: datetime
    warnings: list[str] = Field(
        default_factory=list,
        description="Model-sanity warnings about the spec's DS: figures implausible for a 1 m "
        "arm, such as a model saved in mm (docs/task-files.md, Model sanity). The task is "
        "stored regardless. Made by POST, PUT and GET of one task; list pages leave them empty "
        "(the checks take a few ms per task)",
    )


class TasksPublic(BaseModel):
    data: list[TaskPublic]
    count: int = Field(description="Number of stored tasks (all pages)")


# -- robots -----------------------------------------------------------------------------------


class RobotSummary(BaseModel):
    """One alive robot: what its controller drives and its mode."""

    robot: str
    backend: RobotBackendStatus | None = Field(
        description="Which backend and model, and whether it is simulated; null when its "
        "controller did not answer the status query in time"
    )
    mode: str | None = Field(description="running, holding or fault; null as for backend")
    hold_reason: str | None = None


class RobotsPublic(BaseModel):
    data: list[str] = Field(description="Ids of the robots whose controllers are alive now")
    count: int
    robots: list[RobotSummary] = Field(
        default_factory=list, description="The same robots, with what each drives (sorted)"
    )


class TaskAssignment(_Request):
    """Switch a robot to a stored task."""

    task_id: str = Field(min_length=1, max_length=64, description="Id of a stored task")


class PerturbationCreate(_Request):
    """Open a perturbation session (a remote "virtual human")."""

    limits: SessionLimits = Field(default_factory=SessionLimits)
    label: SessionLabel = ""


class PerturbationPublic(BaseModel):
    """A session's capability: to whoever opened it, and nobody else."""

    session: str = Field(description="Session id, made by the controller")
    key: str = Field(
        description="The session's secret: send it as `X-Session-Key` to push, inspect or close "
        "the session, and sign wrench messages with it (docs/service.md)"
    )
    label: str
    limits: SessionLimits
    wrench_key: str = Field(description="Zenoh key to put 96-byte signed wrench messages on")
    expires_in_s: float = Field(description="The session closes itself after this long [s]")


class SessionsPublic(BaseModel):
    """Every open session of a robot, for the operator (the token's holder): ids, never keys."""

    data: list[SessionEntry]
    count: int


_Component = Annotated[float, Field(strict=True, ge=-1000.0, le=1000.0, allow_inf_nan=False)]


class PulseCreate(_Request):
    """A force held for a while through a session: the API sends it for you at 100 Hz."""

    force_N: Annotated[list[_Component], Field(min_length=3, max_length=3)] = Field(
        description="(fx, fy, fz) [N], world axes"
    )
    torque_Nm: Annotated[list[_Component], Field(min_length=3, max_length=3)] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0], description="(mx, my, mz) [N·m], world axes"
    )
    duration_s: Annotated[float, Field(strict=True, gt=0.0, le=10.0, allow_inf_nan=False)] = Field(
        description="How long the force is held [s]; then it stops at once"
    )


class PulsePublic(BaseModel):
    session: str
    force_N: list[float]
    torque_Nm: list[float]
    duration_s: float
    message_rate_hz: float = Field(description="Wrench messages per second the API sends")


class EventsPublic(BaseModel):
    robot: str
    data: list[ControllerEvent] = Field(description="Newest last")
    count: int


class ConfigPublic(BaseModel):
    """What a dashboard needs to know about this deployment."""

    version: str
    meshcat_url: str | None = Field(description="The 3-D view (pds viz), if one is running")


class StatePublic(BaseModel):
    """The newest state frame the API received from the robot (decimated stream, 50 Hz), as
    `StateFrame.as_dict` makes it (protocol/state_wire.py)."""

    robot: str
    age_s: float = Field(description="Time since the API received this frame [s]")
    sequence: int = Field(description="Tick index")
    time_s: float = Field(description="Controller time [s]")
    mode: str = Field(description="running, holding or fault")
    rejected_wrenches: int
    task_revision: int = Field(
        description="Changes on every task switch, gain change and resume: re-read the task "
        "(GET /v1/robots/{robot}/task) when it differs from the one you read it at"
    )
    q: list[float] = Field(description="Joint positions [rad]")
    dq: list[float] = Field(description="Joint velocities [rad/s]")
    tau: list[float] = Field(description="Applied joint torques [N·m]")
    ee_position: list[float] = Field(description="End-effector position x, world [m]")
    ee_quaternion_wxyz: list[float] = Field(description="End-effector orientation (w, x, y, z)")
    ee_twist: list[float] = Field(description="(v [m/s], ω [rad/s]), world axes")
    external_wrench: list[float] = Field(description="(f [N], m [N·m]) at the end effector")
    external_force_N: float = Field(description="‖f‖ of the external wrench [N]")
    ds_velocity: list[float] = Field(description="f(x), the task DS's velocity at x [m/s]")
    attractor: list[float] = Field(description="The task DS's attractor x*, world [m]")
    distance_to_attractor_m: float = Field(description="‖x − x*‖ [m]")
    velocity_error_m_s: float = Field(description="‖ẋ − f(x)‖ [m/s]")
    passive: bool = Field(
        description="The audit's checks so far (the drawup within the tolerance, no tank "
        "deficit, the tank never below empty); GET …/energy has the full verdict"
    )
    failed_checks: list[str] = Field(
        description="Which of drawup, tank_deficit, tank_below_empty failed (empty if passive)"
    )
    energy: dict[str, float] = Field(
        description=f"[J]: {', '.join(f'{name}_J' for name in ENERGY_FIELDS)}"
    )
    contact_wrench: list[float] | None = Field(
        None,
        description="The surroundings' wrench on the arm through contact as the robot senses "
        "it, (f [N], m [N·m]) about the end effector, world; null where it cannot tell",
    )
    normal_force_N: float | None = Field(
        None, description="A contact task's measured normal force [N]; null without one"
    )
    normal_force_desired_N: float | None = Field(
        None,
        description="What a contact task's force term asks of the contact, γ(d)(F_d + F_i) "
        "[N]; null without one (docs/contact.md)",
    )

    @classmethod
    def of(cls, robot: str, received: ReceivedFrame) -> StatePublic:
        return cls(robot=robot, age_s=received.age_s, **received.frame.as_dict())


class EnergyPublic(BaseModel):
    """The energy audit: the newest frame's energies and the controller's worst residual."""

    robot: str
    sequence: int
    time_s: float
    energy: dict[str, float] = Field(
        description=f"[J]: {', '.join(ENERGY_FIELDS)} (see docs/energy-audit.md)"
    )
    max_passivity_residual_J: float = Field(
        description="Largest W(t) − W(0) − E_supplied(t) since the controller started [J]"
    )
    max_residual_drawup_J: float = Field(
        description="Largest rise of the residual over any interval since the start [J]"
    )
    passivity_tolerance_J: float
    passive: bool = Field(
        description="The controller's verdict: the drawup within the tolerance, no tank "
        "deficit, the tank in [0, s̄] on every tick"
    )
    verdict_reasons: list[str] = Field(description="Why the verdict failed (empty if passive)")


# -- learning ---------------------------------------------------------------------------------


class DemonstrationSetSummary(BaseModel):
    id: str = Field(description="uuid4 hex")
    name: str
    strokes: int = Field(description="How many strokes")
    samples: int = Field(description="Samples in all strokes")
    dim: int = Field(description="The positions' dimension, 2 or 3")
    units: Literal["m", "mm"]
    content_hash: str = Field(description="SHA-256 of the strokes, units and attractor")
    created_at: datetime
    updated_at: datetime


class DemonstrationSetPublic(DemonstrationSetSummary):
    body: DemonstrationSetCreate = Field(description="The set as stored")


class DemonstrationSetsPublic(BaseModel):
    data: list[DemonstrationSetSummary]
    count: int


class LearningJobPublic(BaseModel):
    id: str = Field(description="uuid4 hex")
    request: LearningJobCreate
    state: JobState = Field(
        description="succeeded: its task is stored (task_id); failed: nothing is stored "
        "(detail says why); cancelled or interrupted: asking for it again runs it again"
    )
    progress: float = Field(description="Share done, 0 to 1")
    stage: str = Field(description="What it is doing")
    detail: str | None = Field(None, description="Why it failed, was cancelled or interrupted")
    task_id: str | None = Field(None, description="The stored task that runs the learned DS")
    report: dict[str, Any] | None = Field(
        None,
        description="The learner's report: the certificate, the metrics, the timing "
        "(docs/learning.md)",
    )
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None


class LearningJobsPublic(BaseModel):
    data: list[LearningJobPublic]
    count: int


class RecordingPublic(BaseModel):
    robot: str
    set_id: str | None = Field(description="The stored set the stroke joins, or null: a new set")
    name: str | None = Field(description="The new set's name")
    samples: int = Field(description="Samples recorded so far")
    seconds: float = Field(description="The recorded stroke's duration [s]")
    ended: str | None = Field(description="Why the stroke stopped growing, or null")
