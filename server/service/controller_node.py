"""`pds controller`: one robot's 1 kHz control loop as a Zenoh node.

The loop owns its process. Zenoh callbacks only append to bounded deques (what does not fit is
dropped and counted); the loop drains them at the start of a tick. Each tick:

1. answer queued control requests (status, hold, sessions: at most
   `MAX_CONTROL_REQUESTS_PER_TICK`) and take wrench messages (at most
   `MAX_WRENCH_MESSAGES_PER_TICK`); answer what the change worker refused;
2. read the backend; a non-finite state or a backend error → fault: safe hold (gravity
   compensation and joint damping), an event, and the loop ends;
3. kinematics; a ready task switch, gain change or resume is made once the tank can pay the
   storage it adds (else it waits, up to SWITCH_WAIT_S); controller (or the safe hold); energy
   audit (the sessions' wrenches are the ports). A controller that raises or returns a
   non-finite torque → fault: the loop goes on in the safe hold, reporting the fault;
4. write torques and the summed session wrench (each scaled to its session's budget), step
   (lockstep) or wait for the period (paced);
5. publish the state frame (every tick) and the decimated frame, without blocking.

Nothing from the network can raise out of a callback, the tick or the worker: every input is
bounded in size and nesting before it is parsed (`protocol.commands.parse_request`), parsed by
the protocol's models, and a failure is a counted, logged reject with its reason (`rejects` in
the status), answered with `ok: false` where there is someone to answer.

Task switches, gain changes and resumes are validated and built in a worker thread (a large
LPV model is slow to parse and to precompute), never in the tick. The worker only hands its
results to the tick, which makes every reply: the status is the tick's to read.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import traceback
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import zenoh
from pydantic import TypeAdapter, ValidationError

from pds.protocol import keys
from pds.protocol.bounded_json import BoundedJSONError
from pds.protocol.commands import (
    MAX_REQUEST_BYTES,
    SWITCH_WAIT_S,
    ActiveTask,
    CloseSession,
    ControllerStatus,
    ControlReply,
    EmptyRequest,
    GainsUpdate,
    InspectSession,
    OpenSession,
    SessionRequest,
    as_json,
    parse_request,
)
from pds.protocol.errors import format_validation_error
from pds.protocol.state_wire import WRENCH_SIZE, StateEncoder
from pds.protocol.task import PassiveDSControllerSpec, TaskSpec, parse_task
from pds.server.control.factory import build_controller
from pds.server.control.passive_ds import PassiveDSController
from pds.server.control.robot_model import (
    FloatArray,
    RobotKinematics,
    RobotModel,
    quaternion_wxyz,
)
from pds.server.control.switching import (
    SWITCH_MARGIN_J,
    SwitchCost,
    carries_motion,
    switch_cost,
)
from pds.server.control.task_space import EnergyState, TaskSpaceController
from pds.server.runtime.energy_audit import EnergyAudit
from pds.server.runtime.lockstep import start_configuration
from pds.server.service.pacing import TickPacer
from pds.server.service.wrench_sessions import (
    MAX_WRENCH_MESSAGES_PER_TICK,
    PortMotion,
    SessionRefusedError,
    SessionTable,
    WrenchSession,
)
from pds.sim_backend.backend import Backend
from pds.sim_backend.errors import BackendError

_LOG = logging.getLogger(__name__)

HOLD_DAMPING_NMS_PER_RAD = 5.0
"""Joint damping of the safe hold [N·m·s/rad]."""
MAX_CONTROL_REQUESTS_PER_TICK = 4
CONTROL_INBOX = 256
"""Control requests waiting for the loop; more are dropped (the querier gets no reply)."""
WRENCH_INBOX = 1024
"""Wrench messages waiting for the loop; more are dropped."""
REPORT_INTERVAL_S = 1.0
"""Rejects of one reason are logged and published as events at most this often [s]."""
_SESSION_ADAPTER: TypeAdapter[OpenSession | CloseSession | InspectSession] = TypeAdapter(
    SessionRequest
)
_MODE_CODES = {"running": 0, "holding": 1, "fault": 2}


@dataclass
class _Change:
    """A task switch, gain change or resume, built and waiting to be made."""

    verb: str
    query: zenoh.Query
    task: TaskSpec
    controller: TaskSpaceController
    task_reply: bytes
    carries_motion: bool
    """The same DS and orientation as the running task (a gain change, a resume): the spring
    targets, the damping basis and the schedule clock carry over."""
    deadline_s: float = float("inf")


@dataclass(frozen=True)
class _Refusal:
    """A request the worker could not build: the tick answers it."""

    query: zenoh.Query
    reason: str
    detail: str


class _RequestError(ValueError):
    """A request refused before it changes anything; `reason` labels it for the counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def with_gains(task: TaskSpec, update: GainsUpdate) -> TaskSpec:
    """`task` with the gains of `update`; ValueError if the task has no passive-DS controller."""
    controller = task.controller
    if not isinstance(controller, PassiveDSControllerSpec):
        raise ValueError(
            f"gains: the running task uses the {controller.type} controller; gains apply to "
            "passive_ds"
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
    data = task.model_dump()
    data["controller"] = {**controller.model_dump(), **changes}
    return parse_task(data)


def _request_body(verb: str, query: zenoh.Query) -> dict[str, Any]:
    """The query's body within `verb`'s bounds; _RequestError with the reason."""
    payload = query.payload
    size = 0 if payload is None else len(payload)
    limit = MAX_REQUEST_BYTES[verb]
    if size > limit:  # checked before the payload is even copied out of Zenoh
        raise _RequestError(
            "oversized", f"request body: {size} bytes, more than the {limit} accepted"
        )
    try:
        return parse_request(verb, b"" if payload is None else payload.to_bytes())
    except BoundedJSONError as err:
        raise _RequestError(err.reason, f"request body: {err}") from err


class ControllerNode:
    """One robot: a controller on a backend, with its Zenoh ports.

    Args:
        robot_id: Name in the key expressions (`pds/<robot>/…`).
        task: The task to run from the start.
        session: An open Zenoh session (the node declares its entities on it).
        backend: The robot (simulated or real).
        robot: The controller's model of it.
        paced: Pace ticks to wall time (True), or run them back to back (lockstep).
        decimation: Every how many ticks a visualiser frame is published.
        start_held: Start in the safe hold (as after a restart), until told to resume.
        start_note: Said in the first event (why the controller starts, e.g. after a crash).
    """

    def __init__(
        self,
        robot_id: str,
        task: TaskSpec,
        session: zenoh.Session,
        backend: Backend,
        robot: RobotModel,
        paced: bool = True,
        decimation: int = 20,
        start_held: bool = False,
        start_note: str | None = None,
    ) -> None:
        self._robot_id = keys.check_robot_id(robot_id)
        self._task = task
        self._backend = backend
        self._robot = robot
        self._paced = paced
        self._decimation = decimation
        self._period = backend.period_s
        self._controller = build_controller(task, robot.joint_limits, self._period)
        self._active_task_reply = _active_task_reply(robot_id, task)
        backend.reset(start_configuration(robot, task.start))
        self._audit = EnergyAudit(self._controller.tank_capacity_J)
        self._sessions = SessionTable(robot_id)
        self._encoder = StateEncoder(robot.dof)
        self._task_revision = 0
        """In the state frame: bumped whenever a new controller takes over (every switch, gain
        change and resume builds one), so that readers re-fetch the active task only then."""
        self._revision_controller = self._controller
        self._mode: Literal["running", "holding", "fault"] = "running"
        self._fault: str | None = None
        self._sequence = 0
        self._time_s = 0.0
        self._pacer = TickPacer(self._period)
        self._rejects: Counter[str] = Counter()
        self._refused_commands = 0
        self._last_report_s: dict[str, float] = {}
        self._unreported: Counter[str] = Counter()
        self._hold_energy: EnergyState | None = None
        self._note = start_note
        self._pending: _Change | None = None
        self._ready: deque[_Change] = deque()
        self._refusals: deque[_Refusal] = deque()
        self._build_requests: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue(16)
        self._worker = threading.Thread(target=self._build_changes, name="changes", daemon=True)
        self._worker.start()

        # Filled by Zenoh's threads, drained by the loop. deque.append and popleft are atomic;
        # the lock only guards the drop counters and the length checks.
        self._wrench_inbox: deque[tuple[str, bytes | None, int]] = deque()
        self._control_inbox: deque[tuple[str, zenoh.Query]] = deque()
        self._inbox_lock = threading.Lock()
        self._dropped: Counter[str] = Counter()

        self._session = session
        self._state_pub = session.declare_publisher(
            keys.state(robot_id),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._viz_pub = session.declare_publisher(
            keys.state_decimated(robot_id), congestion_control=zenoh.CongestionControl.DROP
        )
        # Events are rare and matter: a queue of their own, apart from the state frames.
        self._event_pub = session.declare_publisher(
            keys.events(robot_id), priority=zenoh.Priority.INTERACTIVE_HIGH
        )
        self._wrench_sub = session.declare_subscriber(keys.wrench_all(robot_id), self._on_wrench)
        self._queryables = [
            session.declare_queryable(keys.control(robot_id, verb), self._queued(verb))
            for verb in keys.CONTROL_VERBS
        ]
        self._task_queryable = session.declare_queryable(
            keys.active_task(robot_id), self._on_active_task
        )
        self._alive = session.liveliness().declare_token(keys.alive(robot_id))
        if start_held:
            self._hold_energy = self._controller.energy_state()._replace(potential_J=0.0)
            self._mode = "holding"
        if start_note is not None:
            self._event("restart" if start_held else "start", start_note)

    # -- Zenoh callbacks: enqueue only --------------------------------------------------------

    def _on_wrench(self, sample: zenoh.Sample) -> None:
        payload = sample.payload
        size = len(payload)
        with self._inbox_lock:
            if len(self._wrench_inbox) >= WRENCH_INBOX:
                self._dropped["wrench"] += 1
                return
        # A message of the wrong size is rejected for its size: not worth copying.
        self._wrench_inbox.append(
            (str(sample.key_expr), payload.to_bytes() if size == WRENCH_SIZE else None, size)
        )

    def _on_active_task(self, query: zenoh.Query) -> None:
        # Read-only and prebuilt: the reply is an immutable bytes object the tick swaps whole.
        query.reply(query.key_expr, self._active_task_reply)

    def _queued(self, verb: str) -> Any:
        def enqueue(query: zenoh.Query) -> None:
            with self._inbox_lock:
                if len(self._control_inbox) >= CONTROL_INBOX:
                    self._dropped["control"] += 1
                    return  # Zenoh ends the query without a reply once it is dropped
            self._control_inbox.append((verb, query))

        return enqueue

    # -- the loop -----------------------------------------------------------------------------

    def run(self, stop: threading.Event, seconds: float | None = None) -> None:
        """Tick until `stop` is set (or `seconds` of controller time have passed)."""
        ticks = None if seconds is None else round(seconds / self._period)
        if self._paced:
            self._pacer.start()
        previous_q: FloatArray | None = None
        previous_dq: FloatArray | None = None
        previous_jacobian: FloatArray | None = None
        previous_external = np.zeros(self._robot.dof)
        applied: list[tuple[WrenchSession, FloatArray]] = []
        try:
            while not stop.is_set() and (ticks is None or self._sequence < ticks):
                if self._paced:
                    self._pacer.tick_started()
                now = self._sequence * self._period
                self._time_s = now
                self._take_inputs(now)
                try:
                    state = self._backend.read_state()
                    q, dq = state.q, state.dq
                    if not (np.isfinite(q).all() and np.isfinite(dq).all()):
                        raise BackendError("non-finite joint state from the backend")
                except BackendError as err:
                    self._enter_fault(str(err))
                    break
                kin = self._robot.compute(q, dq)
                port_work = 0.0
                if previous_q is not None and previous_jacobian is not None:
                    displacement = q - previous_q
                    port_work = float(previous_external @ displacement)
                    for name in self._sessions.account(
                        applied, previous_jacobian @ displacement, now
                    ):
                        self._event("session_exhausted", f"session {name}: energy budget spent")

                torque, energy = self._command(kin, q, dq, now)
                kinetic = 0.5 * float(dq @ kin.mass_matrix @ dq)
                sample = self._audit.record(kinetic, energy, port_work)

                for name in self._sessions.expire(now):
                    self._event("session_expired", f"session {name}: its TTL ended")
                motion = None
                if previous_dq is not None and len(self._sessions):
                    motion = self._port_motion(kin, dq, previous_dq)
                applied = [] if self._mode == "fault" else self._sessions.wrenches(now, motion)
                wrench = np.zeros(6)
                for _session, session_wrench in applied:
                    wrench += session_wrench
                try:
                    self._backend.write_torques(torque)
                    self._backend.apply_external_wrench(wrench)
                    previous_external = self._backend.external_joint_torque()
                    self._backend.step()
                except BackendError as err:
                    self._enter_fault(str(err))
                    break
                previous_q, previous_dq, previous_jacobian = q, dq, kin.jacobian
                self._publish(now, q, dq, torque, kin, wrench, sample)
                self._sequence += 1
                if self._paced:
                    self._pacer.wait_for_next_tick()
        finally:
            self._build_requests.put(None)
            self._answer_remaining()

    def _command(
        self, kin: RobotKinematics, q: FloatArray, dq: FloatArray, now_s: float
    ) -> tuple[FloatArray, EnergyState]:
        """This tick's torque and the energy state it leaves: the controller's, or the safe
        hold's. A controller that raises or returns a non-finite torque faults into the hold."""
        if self._mode != "fault":
            try:
                gravity_potential = self._robot.gravity_potential(q)
                if self._hold_energy is None:
                    # Settled first: a change is checked, and paid, against the tank as it is.
                    self._controller.settle(kin, q, gravity_potential, now_s)
                self._advance_change(kin, q, now_s)
                if self._hold_energy is None:
                    torque = self._controller.compute(kin, q, dq, gravity_potential, now_s).torque
                    if not np.isfinite(torque).all():
                        raise FloatingPointError("non-finite joint torque")
                    return torque, self._controller.energy_state()
                return self._hold_torque(kin, dq), self._hold_energy
            except Exception as err:  # any failure of the law or a change: hold, never crash
                _log_failure(f"controller {self._robot_id}: the control law failed")
                self._enter_fault(f"controller error: {type(err).__name__}: {err}")
        energy = self._hold_energy or self._controller.energy_state()._replace(potential_J=0.0)
        return self._hold_torque(kin, dq), energy

    def _hold_torque(self, kin: RobotKinematics, dq: FloatArray) -> FloatArray:
        """Gravity compensation and joint damping, within the torque and torque-rate limits of
        the controller's (whose rate state it keeps current, for the resume)."""
        return self._controller.hold_torque(kin, HOLD_DAMPING_NMS_PER_RAD * dq)

    def _port_motion(
        self, kin: RobotKinematics, dq: FloatArray, previous_dq: FloatArray
    ) -> PortMotion:
        """The end effector's predicted motion over the coming tick, for the session budgets."""
        period = self._period
        jacobian = kin.jacobian
        response = (0.5 * period**2) * (jacobian @ kin.mass_matrix_inverse @ jacobian.T)
        # The measured acceleration includes the last tick's wrench; its part is taken out so
        # that the prediction adds this tick's wrench instead.
        free = jacobian @ (dq * period + 0.5 * period * (dq - previous_dq))
        free -= response @ self._sessions.applied_total()
        return PortMotion(free, response)

    def _publish(
        self,
        now_s: float,
        q: FloatArray,
        dq: FloatArray,
        torque: FloatArray,
        kin: RobotKinematics,
        wrench: FloatArray,
        sample: Any,
    ) -> None:
        controller = self._controller
        if controller is not self._revision_controller:
            self._revision_controller = controller
            self._task_revision += 1
        ds = controller.ds
        attractor = ds.attractor
        audit = self._audit
        audit_failures = (
            int(audit.max_drawup_J > audit.tolerance_J)
            | int(audit.deficit_J > 0.0) << 1
            | int(audit.tank_min_J < 0.0) << 2
        )
        frame = self._encoder.encode(
            self._sequence,
            now_s,
            _MODE_CODES[self._mode],
            self._sessions.rejected_total,
            self._task_revision,
            audit_failures,
            (
                q,
                dq,
                torque,
                kin.position,
                quaternion_wxyz(kin.rotation),
                kin.twist,
                wrench,
                ds.velocity(kin.position),
                attractor,
                (float(np.linalg.norm(kin.position - attractor)),),
                (
                    sample.tank_J,
                    sample.kinetic_J,
                    sample.potential_J,
                    sample.storage_J,
                    sample.supplied_J,
                    sample.dissipated_J,
                    sample.residual_J,
                    self._audit.tolerance_J,
                    sample.drawup_J,
                ),
            ),
        )
        self._state_pub.put(frame)
        if self._sequence % self._decimation == 0:
            self._viz_pub.put(frame)

    def _enter_fault(self, reason: str) -> None:
        """Fault: hold with gravity compensation and damping if the backend still takes it."""
        self._mode = "fault"
        self._fault = reason
        self._hold_energy = None
        if self._pending is not None:
            self._reply(self._pending.query, False, f"cancelled: fault ({reason})")
            self._pending = None
        self._event("fault", reason)
        _LOG.error("controller %s: fault: %s", self._robot_id, reason)
        try:
            state = self._backend.read_state()
            if np.isfinite(state.q).all() and np.isfinite(state.dq).all():
                kin = self._robot.compute(state.q, state.dq)
                self._backend.write_torques(self._hold_torque(kin, state.dq))
            self._backend.apply_external_wrench(np.zeros(6))
        except BackendError:
            pass  # the backend refuses even the hold: nothing more can be commanded

    # -- inputs -------------------------------------------------------------------------------

    def _take_inputs(self, now_s: float) -> None:
        """Answer control requests and worker refusals, take wrench messages, count drops."""
        with self._inbox_lock:
            dropped, self._dropped = self._dropped, Counter()
        for inbox, count in dropped.items():
            if inbox == "wrench":
                self._sessions.rejected_total += count
            detail = f"{count} {inbox} messages dropped: the inbox was full"
            self._reject(
                "inbox_full", detail, count, kind="command" if inbox == "control" else inbox
            )
        while self._refusals:
            refusal = self._refusals.popleft()
            self._reject(refusal.reason, refusal.detail)
            self._reply(refusal.query, False, refusal.detail)
        for _ in range(min(MAX_CONTROL_REQUESTS_PER_TICK, len(self._control_inbox))):
            verb, query = self._control_inbox.popleft()
            try:
                reply = self._handle(verb, query, now_s)
            except _RequestError as err:
                self._reject(err.reason, f"{verb}: {err}")
                reply = ControlReply(ok=False, detail=f"{verb}: {err}", status=self.status())
            except Exception as err:  # a bug must not stop the loop: refuse, report, go on
                _log_failure(f"controller {self._robot_id}: a {verb} request failed")
                detail = f"{verb}: internal error ({type(err).__name__}); nothing was changed"
                self._reject("internal_error", detail)
                reply = ControlReply(ok=False, detail=detail, status=self.status())
            if reply is not None:
                self._send(query, as_json(reply))
        for _ in range(min(MAX_WRENCH_MESSAGES_PER_TICK, len(self._wrench_inbox))):
            key, payload, size = self._wrench_inbox.popleft()
            try:
                self._take_wrench(key, payload, size, now_s)
            except Exception as err:  # a bug must not stop the loop: reject, report, go on
                _log_failure(f"controller {self._robot_id}: a wrench message failed")
                self._sessions.rejected_total += 1
                detail = f"internal error ({type(err).__name__})"
                self._reject("internal_error", f"{key}: {detail}", kind="wrench", public=detail)

    def _take_wrench(self, key: str, payload: bytes | None, size: int, now_s: float) -> None:
        """Take one wrench message. Rejects are logged with the key, but published without it:
        a session's id is for its owner."""
        session = keys.session_of(key)
        if session is None or payload is None:
            if session is None:
                self._sessions.rejected_total += 1
                reason, detail = "malformed_key", "not a wrench key"
            else:
                self._sessions.count_unread(session)
                reason, detail = "malformed", f"{size} bytes, expected {WRENCH_SIZE}"
            self._reject(reason, f"{key}: {detail}", kind="wrench", public=detail)
            return
        rejected = self._sessions.receive(session, payload, now_s)
        if rejected is not None:
            name = self._sessions.public_name(session)
            public = f"a message for {name}: {rejected}" if name else rejected.reason
            self._reject(rejected.reason, f"{key}: {rejected}", kind="wrench", public=public)

    def _handle(self, verb: str, query: zenoh.Query, now_s: float) -> ControlReply | None:
        """The reply, or None when the request went on to the worker (which replies)."""
        if verb in ("task", "gains"):
            self._refuse_change(verb)
            self._to_worker(verb, query)
            return None
        body = _request_body(verb, query)
        if verb == "session":
            return self._handle_session(body, now_s)
        try:
            EmptyRequest.model_validate(body)
        except ValidationError as err:
            raise _RequestError(
                "invalid", f"expects an empty body or {{}}: {format_validation_error(err)}"
            ) from err
        if verb == "status":
            return ControlReply(ok=True, status=self.status())
        if verb == "hold":
            return self._hold()
        self._refuse_change(verb)
        if self._mode == "running":
            return ControlReply(ok=True, detail="already running", status=self.status())
        self._to_worker(verb, query)
        return None

    def _to_worker(self, verb: str, query: zenoh.Query) -> None:
        try:
            self._build_requests.put_nowait((verb, query))
        except queue.Full:
            raise _RequestError("inbox_full", "too many requests queued") from None

    def _handle_session(self, body: dict[str, Any], now_s: float) -> ControlReply:
        try:
            request = _SESSION_ADAPTER.validate_python(body)
        except ValidationError as err:
            raise _RequestError("invalid", format_validation_error(err)) from err
        try:
            if isinstance(request, OpenSession):
                if self._mode == "fault":
                    raise _RequestError("refused", f"the controller is in fault ({self._fault})")
                grant = self._sessions.open(request.limits, request.label, now_s)
                self._event("session_opened", f"session {request.label!r}: opened")
                return ControlReply(ok=True, status=self.status(), grant=grant)
            if isinstance(request, CloseSession):
                self._sessions.close(request.session, request.key)
                self._event("session_closed", "a session was closed by its owner")
                return ControlReply(ok=True, status=self.status())
            owned = self._sessions.owned(request.session, request.key)
            return ControlReply(ok=True, status=self.status(), session=owned.status(now_s))
        except SessionRefusedError as err:
            raise _RequestError(err.reason, str(err)) from err

    def _refuse_change(self, verb: str) -> None:
        """_RequestError if the controller's state forbids a `verb` change now."""
        if self._mode == "fault":
            detail = f"the controller is in fault ({self._fault})"
        elif self._mode == "holding" and verb != "resume":
            detail = "the robot is holding; resume first"
        elif self._pending is not None or self._ready:
            detail = f"another change is pending ({self._describe_pending()})"
        else:
            return
        raise _RequestError("refused", detail)

    def _describe_pending(self) -> str:
        change = self._pending or (self._ready[0] if self._ready else None)
        return "none" if change is None else f"{change.verb} to task {change.task.name!r}"

    def _hold(self) -> ControlReply:
        """Safe hold: gravity compensation and joint damping; the tank keeps its level."""
        if self._mode == "fault":
            raise _RequestError("refused", "the controller is in fault")
        if self._mode == "running":
            if self._pending is not None:
                self._reply(self._pending.query, False, "cancelled: the robot was told to hold")
                self._pending = None
            energy = self._controller.energy_state()
            # The task's potential leaves the storage (nothing acts on it any more).
            self._hold_energy = energy._replace(potential_J=0.0)
            self._mode = "holding"
            self._event("hold", "holding: gravity compensation and damping")
        return ControlReply(ok=True, status=self.status())

    def _reject(
        self,
        reason: str,
        detail: str,
        count: int = 1,
        kind: str = "command",
        public: str | None = None,
    ) -> None:
        """Count a rejected input; log it (`detail`) and publish an event (`public`, else
        `detail`) at most once a second per reason, with how many more there were."""
        self._rejects[reason] += count
        if kind == "command":
            self._refused_commands += count
        self._unreported[reason] += count
        last = self._last_report_s.get(reason)
        if last is not None and self._time_s - last < REPORT_INTERVAL_S:
            return
        self._last_report_s[reason] = self._time_s
        many = self._unreported.pop(reason)
        more = f" (and {many - 1} more since the last report)" if many > 1 else ""
        # The handler queues the record for a thread that writes it: no I/O in the tick.
        _LOG.warning("controller %s: rejected (%s): %s%s", self._robot_id, reason, detail, more)
        self._event(f"{kind}_rejected", f"{reason}: {public or detail}{more}")

    # -- the change worker --------------------------------------------------------------------

    def _build_changes(self) -> None:
        """Worker thread: validate and build what task/gains/resume requests ask for. A request
        that fails in any way becomes a refusal for the tick to answer; the worker goes on."""
        while (item := self._build_requests.get()) is not None:
            verb, query = item
            try:
                self._build_change(verb, query)
            except _RequestError as err:
                self._refusals.append(_Refusal(query, err.reason, f"{verb}: {err}"))
            except Exception as err:
                _log_failure(f"controller {self._robot_id}: building a {verb} change failed")
                detail = f"{verb}: could not be built (internal error: {type(err).__name__})"
                self._refusals.append(_Refusal(query, "internal_error", detail))
            # A query is answered for good only once every reference to it is gone: drop ours
            # now rather than when the next request arrives.
            del item, query

    def _build_change(self, verb: str, query: zenoh.Query) -> None:
        body = _request_body(verb, query)
        try:
            if verb == "task":
                unknown = set(body) - {"task"}
                if "task" not in body or unknown:
                    raise _RequestError("invalid", 'expected {"task": <task>} and nothing else')
                task = parse_task(body["task"])
            elif verb == "gains":
                task = with_gains(self._task, GainsUpdate.model_validate(body))
            else:
                task = self._task
            controller = build_controller(task, self._robot.joint_limits, self._period)
        except ValidationError as err:
            raise _RequestError("invalid", format_validation_error(err)) from err
        except ValueError as err:
            message = str(err).removeprefix(f"{verb}: ")
            raise _RequestError("invalid", message) from err
        # JSON of a large model is slow: made here, swapped in by the tick when it switches.
        task_reply = _active_task_reply(self._robot_id, task)
        self._ready.append(
            _Change(verb, query, task, controller, task_reply, carries_motion(self._task, task))
        )

    def _advance_change(self, kin: RobotKinematics, q: FloatArray, now_s: float) -> None:
        """Make the pending change once the tank can pay the storage it adds."""
        if self._pending is None:
            if not self._ready:
                return
            self._pending = self._ready.popleft()
            self._pending.deadline_s = now_s + SWITCH_WAIT_S
        change = self._pending
        if self._hold_energy is not None:
            if change.carries_motion:
                # Before the cost: the carried spring targets are part of the new potential.
                change.controller.continue_motion_of(self._controller)
            cost = change.controller.potential_at(kin, q, now_s)
            margin = SWITCH_MARGIN_J + change.controller.first_period_charge_J(kin)
            level = self._hold_energy.tank_J
            if cost + margin > level and isinstance(change.controller, PassiveDSController):
                # Far from the attractor after a hold the task's potential can exceed the
                # tank: resume with a λ_1 the tank affords; it climbs back as the arm closes in.
                budget = max(level - 2 * margin, 0.0)
                cost = change.controller.fit_potential(kin, q, now_s, budget)
            affordable = SwitchCost(cost, margin).affordable(level)
        else:
            offer = switch_cost(
                self._controller, change.controller, kin, q, now_s, change.carries_motion
            )
            cost, level = offer.cost_J, self._controller.energy_state().tank_J
            affordable = offer.affordable(level)
        if affordable:
            if self._hold_energy is not None:
                change.controller.resume_from(self._controller, max(cost, 0.0))
                self._hold_energy = None
                self._mode = "running"
            else:
                change.controller.take_over_from(self._controller, cost)
            self._controller = change.controller
            self._audit.tank_capacity_J = change.controller.tank_capacity_J
            self._task = change.task
            self._active_task_reply = change.task_reply
            self._pending = None
            detail = f"{change.verb}: task {change.task.name!r} active, {cost:.3f} J paid"
            self._event("task_switched" if change.verb != "resume" else "resume", detail)
            self._reply(change.query, True, detail)
        elif now_s >= change.deadline_s:
            self._pending = None
            self._refused_commands += 1
            detail = (
                f"{change.verb}: refused, it would add {cost:.3f} J to the storage and the tank "
                f"holds {level:.3f} J (waited {SWITCH_WAIT_S:g} s for it to afford the change)"
            )
            self._event("change_refused", detail)
            self._reply(change.query, False, detail)

    # -- replies and events -------------------------------------------------------------------

    def _reply(self, query: zenoh.Query, ok: bool, detail: str) -> None:
        self._send(query, as_json(ControlReply(ok=ok, detail=detail, status=self.status())))

    def _send(self, query: zenoh.Query, payload: bytes) -> None:
        try:
            query.reply(query.key_expr, payload)
        except zenoh.ZError as err:  # the querier is gone: nobody to answer
            _LOG.debug("controller %s: reply not sent: %s", self._robot_id, err)

    def _answer_remaining(self) -> None:
        pending = [c.query for c in ([self._pending] if self._pending else []) + list(self._ready)]
        pending += [query for _verb, query in self._control_inbox]
        pending += [refusal.query for refusal in self._refusals]
        self._control_inbox.clear()
        self._ready.clear()
        self._refusals.clear()
        self._pending = None
        for query in pending:
            self._reply(query, False, "controller stopping")

    def _event(self, kind: str, detail: str) -> None:
        """Publish an event (rare and small: callers rate-limit the frequent kinds)."""
        self._event_pub.put(
            json.dumps(
                {"type": kind, "robot": self._robot_id, "time_s": self._time_s, "detail": detail}
            ).encode()
        )

    def timing_report(self) -> dict[str, Any]:
        """Pacing figures of the run so far (paced mode; see `TickPacer.report`)."""
        return self._pacer.report()

    def status(self) -> ControllerStatus:
        """The controller's status now (the tick's thread only)."""
        energy = self._hold_energy or self._controller.energy_state()
        verdict = self._audit.verdict
        return ControllerStatus(
            robot=self._robot_id,
            mode=self._mode,
            task=self._task.name,
            sequence=self._sequence,
            time_s=self._time_s,
            tank_J=energy.tank_J,
            max_passivity_residual_J=max(self._audit.max_residual_J, 0.0),
            max_residual_drawup_J=self._audit.max_drawup_J,
            passivity_tolerance_J=self._audit.tolerance_J,
            passive=verdict.passive,
            verdict_reasons=list(verdict.reasons),
            rejected_wrenches=self._sessions.rejected_total,
            rejected_commands=self._refused_commands,
            rejects=dict(self._rejects),
            deadline_misses=self._pacer.deadline_misses,
            sessions=self._sessions.statuses(self._time_s),
            pending_change=None if self._pending is None else self._describe_pending(),
            fault=self._fault,
            note=self._note,
        )

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        self._alive.undeclare()
        for queryable in (*self._queryables, self._task_queryable):
            queryable.undeclare()
        self._wrench_sub.undeclare()
        for publisher in (self._state_pub, self._viz_pub, self._event_pub):
            publisher.undeclare()


def _log_failure(what: str) -> None:
    """Log the exception being handled, as text: a log record that kept the traceback would
    keep its frames, and with them the Zenoh query being answered, whose final message Zenoh
    sends only once the query is freed."""
    _LOG.error("%s\n%s", what, traceback.format_exc())


def _active_task_reply(robot_id: str, task: TaskSpec) -> bytes:
    return ActiveTask(robot=robot_id, task=task).model_dump_json().encode()
