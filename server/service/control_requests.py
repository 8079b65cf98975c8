"""The control verbs' requests as the controller node takes them: a body read within its verb's
bounds (`request_body`), the error that refuses a request with a reason for the counters
(`RequestError`), what answering one comes to (`Answer`), the session verb on the node's
session table (`answer_session`), and the task switches, gain changes and resumes that the
node's worker builds off the tick (`build_change`) and queues for it (`QueuedChange`,
`Refusal`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh
from pydantic import TypeAdapter, ValidationError

from pds.protocol import keys
from pds.protocol.bounded_json import BoundedJSONError
from pds.protocol.commands import (
    MAX_REQUEST_BYTES,
    ActiveTask,
    CloseSession,
    GainsUpdate,
    InspectSession,
    ListSessions,
    OpenSession,
    RevokeSession,
    SessionEntry,
    SessionGrant,
    SessionRequest,
    SessionStatus,
    parse_request,
)
from pds.protocol.errors import format_validation_error
from pds.protocol.task import PassiveDSControllerSpec, TaskSpec, parse_task
from pds.server.control.control_loop import Change
from pds.server.control.factory import build_controller
from pds.server.control.robot_model import JointLimits
from pds.server.control.switching import carries_motion
from pds.server.service.wrench_session import SessionRefusedError
from pds.server.service.wrench_sessions import SessionTable

_SESSION_ADAPTER: TypeAdapter[
    OpenSession | CloseSession | InspectSession | ListSessions | RevokeSession
] = TypeAdapter(SessionRequest)


class RequestError(ValueError):
    """A request refused before it changes anything; `reason` labels it for the counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


class Answer:
    """What handling a request on the tick came to, for the outbox to send."""

    def __init__(
        self,
        ok: bool,
        detail: str | None = None,
        grant: SessionGrant | None = None,
        session: SessionStatus | None = None,
        sessions: tuple[SessionEntry, ...] | None = None,
        seal_to: str | None = None,
    ) -> None:
        self.ok, self.detail, self.grant, self.session = ok, detail, grant, session
        self.sessions, self.seal_to = sessions, seal_to


@dataclass(frozen=True)
class QueuedChange:
    """A task switch, gain change or resume, built, with whom to answer."""

    query: zenoh.Query
    change: Change
    task_reply: bytes
    """The active task's reply once it is made (JSON of a large model is slow: made by the
    worker, swapped in by the tick)."""


@dataclass(frozen=True)
class Refusal:
    """A request the worker could not build: the tick answers it."""

    query: zenoh.Query
    reason: str
    detail: str


def request_body(verb: str, query: zenoh.Query) -> dict[str, Any]:
    """The query's body within `verb`'s bounds; RequestError with the reason."""
    payload = query.payload
    size = 0 if payload is None else len(payload)
    limit = MAX_REQUEST_BYTES[verb]
    if size > limit:  # checked before the payload is even copied out of Zenoh
        raise RequestError(
            "oversized", f"request body: {size} bytes, more than the {limit} accepted"
        )
    try:
        return parse_request(verb, b"" if payload is None else payload.to_bytes())
    except BoundedJSONError as err:
        raise RequestError(err.reason, f"request body: {err}") from err


def answer_session(
    sessions: SessionTable,
    body: dict[str, Any],
    identity: str,
    now_s: float,
    fault: str | None,
    event: Callable[[str, str], None],
) -> Answer:
    """The session verb asked as `identity`: open, close or inspect one's own session, or (as
    the operator) list and revoke any; `fault`: the controller's, which refuses an open (None:
    not in fault); `event` publishes what changed (kind, detail)."""
    try:
        request = _SESSION_ADAPTER.validate_python(body)
    except ValidationError as err:
        raise RequestError("invalid", format_validation_error(err)) from err
    try:
        if isinstance(request, OpenSession):
            if fault is not None:
                raise RequestError("refused", f"the controller is in fault ({fault})")
            grant = sessions.open(request.limits, request.label, now_s, identity)
            event("session_opened", f"session {request.label!r} of {identity!r}: opened")
            return Answer(True, grant=grant, seal_to=request.seal_to)
        if isinstance(request, CloseSession):
            sessions.revoke(sessions.proven(request.session, "close", request.proof).session_id)
            event("session_closed", "a session was closed by its owner")
            return Answer(True)
        if isinstance(request, InspectSession):
            owned = sessions.proven(request.session, "inspect", request.proof)
            return Answer(True, session=owned.status(now_s))
        if identity != keys.OPERATOR_IDENTITY:
            raise RequestError(
                "not_operator",
                f"session: {request.action!r} is for the operator identity, asked as {identity!r}",
            )
        if isinstance(request, ListSessions):
            return Answer(True, sessions=tuple(sessions.entries(now_s)))
        name = sessions.revoke(request.session)
        event("session_revoked", f"session {name}: revoked by the operator")
        return Answer(True)
    except SessionRefusedError as err:
        raise RequestError(err.reason, str(err)) from err


def with_gains(task: TaskSpec, update: GainsUpdate) -> TaskSpec:
    """`task` with the gains of `update`; ValueError if the task has no passive-DS controller
    (a contact task's force setpoint alone changes under either controller), or a force
    setpoint is asked of a task without contact."""
    controller = task.controller
    data = task.model_dump()
    if update.contact_force_N is not None:
        if task.contact is None:
            raise ValueError(
                "gains: contact_force_N: the running task has no contact section (a surface "
                "to press on); submit a contact task first (docs/contact.md)"
            )
        data["contact"] = {**task.contact.model_dump(), "force_N": update.contact_force_N}
    only_force = update.model_dump(exclude_none=True).keys() <= {"contact_force_N"}
    if only_force and update.contact_force_N is not None:
        return parse_task(data)
    if not isinstance(controller, PassiveDSControllerSpec):
        raise ValueError(
            f"gains: the running task uses the {controller.type} controller; gains apply to "
            "passive_ds (of a contact task's, contact_force_N alone applies to either)"
        )
    changes: dict[str, Any] = {}
    if update.lambdas_Ns_per_m is not None:
        changes["lambdas_Ns_per_m"] = update.lambdas_Ns_per_m
    if update.schedule is not None:
        changes["schedule"] = update.schedule.model_dump()
    if update.capacity_J is not None:
        tank = controller.tank.model_dump()
        tank["capacity_J"] = update.capacity_J
        tank["initial_J"] = min(tank["initial_J"], update.capacity_J)
        changes["tank"] = tank
    data["controller"] = {**controller.model_dump(), **changes}
    return parse_task(data)


def check_contact_force(task: TaskSpec, max_force_N: float) -> None:
    """ValueError if `task` presses harder than the robot's interaction bound allows."""
    if task.contact is not None and task.contact.force_N > max_force_N:
        raise ValueError(
            f"contact.force_N: {task.contact.force_N:g} N is above this robot's interaction "
            f"bound, {max_force_N:g} N (robots.md)"
        )


def build_change(
    verb: str,
    body: dict[str, Any],
    running: TaskSpec,
    joint_limits: JointLimits,
    period_s: float,
    max_contact_force_N: float = math.inf,
) -> Change:
    """The change a task, gains or resume request (its `body`) asks of the `running` task,
    validated and built: its controller for an arm within `joint_limits`, ticking every
    `period_s` [s], pressing no harder than `max_contact_force_N` [N]. RequestError with the
    reason if it cannot be."""
    try:
        if verb == "task":
            unknown = set(body) - {"task"}
            if "task" not in body or unknown:
                raise RequestError("invalid", 'expected {"task": <task>} and nothing else')
            task = parse_task(body["task"])
        elif verb == "gains":
            task = with_gains(running, GainsUpdate.model_validate(body))
        else:
            task = running
        check_contact_force(task, max_contact_force_N)
        controller = build_controller(task, joint_limits, period_s)
    except ValidationError as err:
        raise RequestError("invalid", format_validation_error(err)) from err
    except ValueError as err:
        message = str(err).removeprefix(f"{verb}: ")
        raise RequestError("invalid", message) from err
    return Change(verb, task, controller, carries_motion(running, task))


def active_task_reply(robot_id: str, task: TaskSpec) -> bytes:
    """The reply to an `active_task` query while `task` runs."""
    return ActiveTask(robot=robot_id, task=task).model_dump_json().encode()
