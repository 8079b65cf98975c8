"""Requests and replies of the controller's queryables (`pds/<robot>/control/<verb>`), as JSON.

Every reply is a `ControlReply`: `ok`, a precise `detail` when not ok, and the controller's
status after the request. A request that is invalid changes nothing.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from pds.protocol.task import GainScheduleSpec, TaskSpec

SessionId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


class _Message(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SessionLimits(_Message):
    """Limits of one perturbation session (a remote "virtual human")."""

    max_force_N: Annotated[float, Field(strict=True, gt=0.0, le=200.0, allow_inf_nan=False)] = (
        Field(30.0, description="Largest accepted force norm [N]; larger messages are rejected")
    )
    energy_budget_J: Annotated[
        float, Field(strict=True, gt=0.0, le=1000.0, allow_inf_nan=False)
    ] = Field(20.0, description="Work the session may do on the robot [J]; then its force stops")
    ttl_s: Annotated[float, Field(strict=True, gt=0.0, le=86400.0, allow_inf_nan=False)] = Field(
        600.0, description="The session closes itself this long after opening [s]"
    )


class OpenSession(_Message):
    """Open a perturbation session: forces may then be put on `pds/<robot>/wrench/<session>`."""

    action: Literal["open"] = "open"
    session: SessionId
    limits: SessionLimits = Field(default_factory=SessionLimits)


class CloseSession(_Message):
    """Close a session: its force ramps to zero."""

    action: Literal["close"] = "close"
    session: SessionId


SessionRequest = Annotated[OpenSession | CloseSession, Field(discriminator="action")]


class GainsUpdate(_Message):
    """New gains (or a gain schedule) for the running passive-DS task; fields left out keep
    their value.

    The change is passive: the storage it adds (λ_1 V_C with the new λ_1) is paid from the tank,
    waiting up to `SWITCH_WAIT_S` until the tank can pay; otherwise it is refused.
    """

    lambdas_Ns_per_m: (
        Annotated[
            list[Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)]],
            Field(min_length=1),
        ]
        | None
    ) = Field(None, description="λ_1..λ_N [N·s/m], or one value for all")
    capacity_J: Annotated[float, Field(strict=True, gt=0.0, allow_inf_nan=False)] | None = Field(
        None, description="Tank capacity s̄ [J]"
    )
    schedule: GainScheduleSpec | None = Field(
        None,
        description="Gains piecewise linear in time since the change or in the distance to the "
        "attractor; λ_1 rises only as fast as the tank can pay",
    )


SWITCH_WAIT_S = 5.0
"""How long a task switch or gain change may wait for the tank to afford it [s]."""


class SessionStatus(_Message):
    """One session as the controller sees it."""

    session: str
    limits: SessionLimits
    messages: int
    rejected: int
    work_J: float = Field(description="Positive work the session's force has done [J]")
    force_N: list[float] = Field(description="Force currently applied, world axes [N]")
    state: Literal["active", "silent", "exhausted"]
    expires_in_s: float


class ControllerEvent(BaseModel):
    """One JSON message on `pds/<robot>/events` (a task switch, a refused change, a fault …)."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    type: Annotated[str, Field(min_length=1, max_length=64)]
    robot: Annotated[str, Field(min_length=1, max_length=64)]
    time_s: Annotated[float, Field(allow_inf_nan=False)]
    detail: Annotated[str, Field(max_length=2000)] = ""


class ActiveTask(_Message):
    """The task a controller runs now, gains included (the `active_task` queryable)."""

    robot: str
    task: TaskSpec


class ControllerStatus(_Message):
    """What `status` reports."""

    version: Literal[1] = Field(1, description="Format version of the command messages")
    robot: str
    mode: Literal["running", "holding", "fault"]
    task: str
    sequence: int
    time_s: float
    tank_J: float
    max_passivity_residual_J: float
    passivity_tolerance_J: float
    rejected_wrenches: int
    rejected_commands: int
    deadline_misses: int
    sessions: list[SessionStatus]
    pending_change: str | None = Field(
        None, description="A task switch or gain change waiting for the tank, if any"
    )
    fault: str | None = None


class ControlReply(_Message):
    """The answer to every control request."""

    ok: bool
    detail: str | None = None
    status: ControllerStatus | None = None


def reply_error(detail: str, status: ControllerStatus | None = None) -> ControlReply:
    """A refusal with its reason."""
    return ControlReply(ok=False, detail=detail, status=status)


def as_json(reply: ControlReply) -> bytes:
    """The wire form of a reply."""
    return reply.model_dump_json().encode()


def parse_json_object(payload: bytes) -> dict[str, Any]:
    """A request body as a JSON object (empty body = {}); ValueError with the reason."""
    if not payload:
        return {}
    try:
        value = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"request body is not JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise ValueError(f"request body: expected a JSON object, got {type(value).__name__}")
    return value
