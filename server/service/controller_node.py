"""`pds controller`: one robot's 1 kHz control loop as a Zenoh node.

The node joins four parts: its Zenoh ports (`ports.ControllerPorts`: the callbacks only queue
or answer from immutable objects), the control loop (`control.control_loop.ControlLoop`: the
tick's law, virtual force port and audit, the same as a lockstep simulation runs), the queue
of changes (`control.change_queue.ChangeQueue`) and the status (`status`: a snapshot swapped
in every few ticks, and an outbox thread that makes and sends every reply and event). Each
tick:

1. answer queued control requests (hold, sessions, hostile status queries: at most
   `MAX_CONTROL_REQUESTS_PER_TICK`) and take wrench messages (at most
   `MAX_WRENCH_MESSAGES_PER_TICK`); answer what the change worker refused;
2. read the backend; a non-finite state or a backend error → fault: safe hold (gravity
   compensation and joint damping), an event, and the loop ends;
3. the control loop's step: kinematics; the pending task switch, gain change or resume if the
   tank can pay the storage it adds (else it waits, up to SWITCH_WAIT_S); the controller (or
   the safe hold); the sessions' wrenches added to the command as Jᵀ F (each scaled to its
   session's budget); the energy audit. A controller that raises or returns a non-finite
   torque → fault: the loop goes on in the safe hold, reporting the fault;
4. write the torques, step (lockstep) or wait for the period (paced);
5. publish the state frame (every tick) and the decimated frame, without blocking.

Nothing from the network can raise out of a callback, the tick or the worker: every input is
bounded in size and nesting before it is parsed (`protocol.commands.parse_request`), parsed by
the protocol's models, and a failure is a counted, logged reject with its reason (`rejects` in
the status), answered with `ok: false` where there is someone to answer.

Task switches, gain changes and resumes are validated and built in a worker thread (a large
LPV model is slow to parse and to precompute), never in the tick. The worker only queues its
results for the tick, which makes every decision; the outbox sends the replies.
"""

from __future__ import annotations

import logging
import queue
import threading
import traceback
from collections import Counter, deque
from typing import Any

import numpy as np
import zenoh
from pydantic import ValidationError

from pds.protocol import keys
from pds.protocol.commands import SWITCH_WAIT_S, ControllerStatus, EmptyRequest
from pds.protocol.errors import format_validation_error
from pds.protocol.robots import InteractionBounds
from pds.protocol.state_wire import WRENCH_SIZE, StateEncoder, WireError
from pds.protocol.task import TaskSpec
from pds.server.control.change_queue import ChangeQueue
from pds.server.control.control_loop import ControlLoop, TickRecord
from pds.server.control.robot_model import RobotModel
from pds.server.control.start_pose import start_configuration
from pds.server.service.control_requests import (
    Answer,
    QueuedChange,
    Refusal,
    RequestError,
    active_task_reply,
    answer_session,
    build_change,
    check_contact_force,
    request_body,
)
from pds.server.service.ports import ControllerPorts
from pds.server.service.session_port import SessionForcePort
from pds.server.service.status import SNAPSHOT_TICKS, Event, Outbox, Reply, StatusSnapshot
from pds.server.service.tick_frame import encode_tick
from pds.server.service.wrench_sessions import (
    MAX_WRENCH_MESSAGES_PER_TICK,
    TELEOP_MESSAGE_SIZES,
    SessionTable,
)
from pds.sim_backend.backend import Backend, FloatArray
from pds.sim_backend.errors import BackendError
from pds.sim_backend.pacing import TickPacer

_LOG = logging.getLogger(__name__)

MAX_CONTROL_REQUESTS_PER_TICK = 4
REPORT_INTERVAL_S = 1.0
"""Rejects of one reason are logged and published as events at most this often [s]."""


class ControllerNode:
    """One robot: a control loop on a backend, with its Zenoh ports.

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
        bounds: What all perturbation sessions together may do (default: the robot
            profile's).
        initial_q: Where a simulated arm starts [rad], instead of the task's start pose (a
            restarted controller resumes from its last published state); ignored on a real
            arm, which starts where it is.
        initial_dq: Its joint velocities there [rad/s] (default 0).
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
        bounds: InteractionBounds | None = None,
        initial_q: FloatArray | None = None,
        initial_dq: FloatArray | None = None,
    ) -> None:
        self._robot_id = keys.check_robot_id(robot_id)
        self._backend = backend
        self._robot = robot
        self._paced = paced and not backend.paces_itself
        self._decimation = decimation
        self._period = backend.period_s
        interaction = bounds or robot.profile.interaction
        self._max_contact_force_N = interaction.max_force_N
        check_contact_force(task, self._max_contact_force_N)
        self._sessions = SessionTable(robot_id, self._period, interaction)
        self._port = SessionForcePort(self._sessions, self._period, self._event)
        self.loop = ControlLoop(
            robot, task, self._period, virtual_port=self._port, start_held=start_held
        )
        """The control loop (its controller, audit and mode)."""
        if backend.simulated and initial_q is not None:
            backend.reset(initial_q, initial_dq)
        elif backend.simulated:
            backend.reset(start_configuration(robot, task.start))
        # else a real arm: it starts where it is, and the task's start pose is not used.
        self._encoder = StateEncoder(robot.dof)
        self._task_revision = 0
        """In the state frame: bumped on every switch, gain change and resume the loop makes,
        so that readers re-fetch the active task only then."""
        self._sequence = 0
        self._time_s = 0.0
        self._pacer = TickPacer(self._period)
        self._rejects: Counter[str] = Counter()
        self._refused_commands = 0
        self._last_report_s: dict[str, float] = {}
        self._unreported: Counter[str] = Counter()
        self._note = start_note
        self._hold_reason: str | None = "started held" if start_held else None
        self._changes: ChangeQueue[QueuedChange] = ChangeQueue(SWITCH_WAIT_S)
        self._refusals: deque[Refusal] = deque()
        self._build_requests: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue(16)

        self._ports = ControllerPorts(robot_id, session, active_task_reply(robot_id, task))
        self._outbox = Outbox(self._ports.events.put)
        self._outbox.start()
        self._ports.snapshot = self._snapshot()
        self._worker = threading.Thread(target=self._build_changes, name="changes", daemon=True)
        self._worker.start()
        if start_note is not None:
            self._event("restart" if start_held else "start", start_note)

    @property
    def _task(self) -> TaskSpec:
        return self.loop.task

    # -- the loop -----------------------------------------------------------------------------

    def run(self, stop: threading.Event, seconds: float | None = None) -> None:
        """Tick until `stop` is set (or `seconds` of controller time have passed)."""
        ticks = None if seconds is None else round(seconds / self._period)
        if self._paced:
            self._pacer.start()
        loop = self.loop
        try:
            while not stop.is_set() and (ticks is None or self._sequence < ticks):
                if self._paced:
                    self._pacer.tick_started()
                now = self._sequence * self._period
                self._time_s = now
                answered = self._take_inputs(now)
                try:
                    state = self._backend.read_state()
                    if not (np.isfinite(state.q).all() and np.isfinite(state.dq).all()):
                        raise BackendError("non-finite joint state from the backend")
                except BackendError as err:
                    self._enter_fault(str(err))
                    break
                if loop.mode == "running":
                    reason = self._backend.hold_reason()
                    if reason is not None:
                        self._hold_for_the_robot(reason)
                queued = self._changes.due(now) if loop.mode != "fault" else None
                record = loop.step(state, now, None if queued is None else queued.change)
                if record.fault is not None:
                    _LOG.error(
                        "controller %s: the control law failed\n%s",
                        self._robot_id,
                        loop.fault_traceback,
                    )
                    self._on_fault(record.fault)
                elif queued is not None and record.attempt is not None:
                    answered |= self._settle_change(queued, record)
                self._port.applied_scale = record.virtual_scale
                try:
                    self._backend.write_torques(record.torque)
                    self._backend.step()
                except BackendError as err:
                    self._enter_fault(str(err))
                    break
                self._publish(record, state.external_wrench)
                for key, packet in self._port.take_outgoing():
                    self._ports.put_teleop(key, packet)
                if self._sequence % SNAPSHOT_TICKS == 0:
                    tolerance = self.loop.audit.tolerance_J
                    for kind, detail in self._sessions.passivity_events(now, tolerance):
                        # Queued for the log's own thread: no I/O in the tick.
                        _LOG.warning("controller %s: %s: %s", self._robot_id, kind, detail)
                        self._event(kind, detail)
                if answered or self._sequence % SNAPSHOT_TICKS == 0:
                    self._ports.snapshot = self._snapshot()
                self._sequence += 1
                if self._paced:
                    self._pacer.wait_for_next_tick()
        finally:
            self._build_requests.put(None)
            self._answer_remaining()
            self._ports.snapshot = self._snapshot()
            self._outbox.close()

    def _settle_change(self, queued: QueuedChange, record: TickRecord) -> bool:
        """Answer a change the loop made, or one whose wait ran out; whether it was either."""
        attempt = record.attempt
        assert attempt is not None
        change = queued.change
        if attempt.made:
            self._changes.made()
            self._task_revision += 1
            self._ports.active_task_reply = queued.task_reply
            detail = f"{change.verb}: task {change.task.name!r} active, {attempt.cost_J:.3f} J paid"
            self._event("task_switched" if change.verb != "resume" else "resume", detail)
            self._reply(queued.query, True, detail)
            return True
        if self._changes.expired(record.time_s) is None:
            return False
        self._refused_commands += 1
        detail = (
            f"{change.verb}: refused, it would add {attempt.cost_J:.3f} J to the storage and the "
            f"tank holds {attempt.tank_J:.3f} J (waited {SWITCH_WAIT_S:g} s for it to afford "
            "the change)"
        )
        self._event("change_refused", detail)
        self._reply(queued.query, False, detail)
        return True

    def _publish(self, record: TickRecord, sensed_wrench: FloatArray | None = None) -> None:
        self.loop.audit.record_port_margin(self._sessions.worst_margin_J)
        frame = encode_tick(
            self._encoder,
            self._sequence,
            record,
            self.loop,
            self._sessions,
            self._task_revision,
            sensed_wrench,
        )
        self._ports.state.put(frame)
        if self._sequence % self._decimation == 0:
            self._ports.state_decimated.put(frame)

    def _on_fault(self, reason: str) -> None:
        """The loop entered a fault: cancel the pending change, report."""
        pending = self._changes.cancel_pending()
        if pending is not None:
            self._reply(pending.query, False, f"cancelled: fault ({reason})")
        self._event("fault", reason)
        _LOG.error("controller %s: fault: %s", self._robot_id, reason)

    def _enter_fault(self, reason: str) -> None:
        """Fault: hold with gravity compensation and damping if the backend still takes it."""
        self.loop.enter_fault(reason)
        self._on_fault(reason)
        try:
            state = self._backend.read_state()
            if np.isfinite(state.q).all() and np.isfinite(state.dq).all():
                kin = self._robot.compute(state.q, state.dq)
                self._backend.write_torques(self.loop.hold_torque(kin, state.dq))
        except BackendError:
            pass  # the backend refuses even the hold: nothing more can be commanded

    # -- inputs -------------------------------------------------------------------------------

    def _take_inputs(self, now_s: float) -> bool:
        """Answer control requests and worker refusals, take wrench messages, count drops;
        whether anything was answered (the status snapshot is then renewed)."""
        answered = False
        for inbox, count in self._ports.take_dropped().items():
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
            answered = True
        control_inbox = self._ports.control_inbox
        for _ in range(min(MAX_CONTROL_REQUESTS_PER_TICK, len(control_inbox))):
            verb, query = control_inbox.popleft()
            try:
                answer = self._handle(verb, query, now_s)
            except RequestError as err:
                self._reject(err.reason, f"{verb}: {err}")
                answer = Answer(False, f"{verb}: {err}")
            except Exception as err:  # a bug must not stop the loop: refuse, report, go on
                _log_failure(f"controller {self._robot_id}: a {verb} request failed")
                detail = f"{verb}: internal error ({type(err).__name__}); nothing was changed"
                self._reject("internal_error", detail)
                answer = Answer(False, detail)
            if answer is not None:
                self._outbox.put(
                    Reply(
                        query,
                        answer.ok,
                        answer.detail,
                        self._renew_snapshot(),
                        grant=answer.grant,
                        seal_to=answer.seal_to,
                        session=answer.session,
                        sessions=answer.sessions,
                    )
                )
            answered = True
        wrench_inbox = self._ports.wrench_inbox
        for _ in range(min(MAX_WRENCH_MESSAGES_PER_TICK, len(wrench_inbox))):
            key, payload, size = wrench_inbox.popleft()
            try:
                self._take_wrench(key, payload, size, now_s)
            except Exception as err:  # a bug must not stop the loop: reject, report, go on
                _log_failure(f"controller {self._robot_id}: a wrench message failed")
                self._sessions.rejected_total += 1
                detail = f"internal error ({type(err).__name__})"
                self._reject("internal_error", f"{key}: {detail}", kind="wrench", public=detail)
        return answered

    def _take_wrench(self, key: str, payload: bytes | None, size: int, now_s: float) -> None:
        """Take one wrench message or teleoperation packet. Rejects are logged with the key,
        but published without it: a session's id is for its owner."""
        teleop_session = keys.teleop_session_of(key)
        if teleop_session is not None:
            self._take_teleop(key, teleop_session, payload, size, now_s)
            return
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
            self._reject_received(key, session, rejected, "a message")

    def _take_teleop(
        self, key: str, session: str, payload: bytes | None, size: int, now_s: float
    ) -> None:
        if payload is None:
            self._sessions.count_unread(session)
            sizes = ", ".join(map(str, sorted(TELEOP_MESSAGE_SIZES)))
            detail = f"{size} bytes, expected one of {sizes}"
            self._reject("malformed", f"{key}: {detail}", kind="wrench", public=detail)
            return
        rejected = self._sessions.receive_teleop(session, payload, now_s)
        if rejected is not None:
            self._reject_received(key, session, rejected, "a packet")

    def _reject_received(self, key: str, session: str, rejected: WireError, what: str) -> None:
        """Reject `what` ("a message", "a packet") that `session` refused: logged with its
        key, published with the session's public name only."""
        name = self._sessions.public_name(session)
        public = f"{what} for {name}: {rejected}" if name else rejected.reason
        self._reject(rejected.reason, f"{key}: {rejected}", kind="wrench", public=public)

    def _handle(self, verb: str, query: zenoh.Query, now_s: float) -> Answer | None:
        """The answer, or None when the request went on to the worker (which replies)."""
        if verb in ("task", "gains"):
            self._refuse_change(verb)
            self._to_worker(verb, query)
            return None
        body = request_body(verb, query)
        if verb == "session":
            identity = keys.identity_of(str(query.key_expr))
            if identity is None:
                raise RequestError("invalid", "session: asked on a key with no identity")
            fault = self.loop.fault if self.loop.mode == "fault" else None
            return answer_session(self._sessions, body, identity, now_s, fault, self._event)
        try:
            EmptyRequest.model_validate(body)
        except ValidationError as err:
            raise RequestError(
                "invalid", f"expects an empty body or {{}}: {format_validation_error(err)}"
            ) from err
        if verb == "status":
            return Answer(True)
        if verb == "hold":
            return self._hold()
        self._refuse_change(verb)
        if self.loop.mode == "running":
            return Answer(True, "already running")
        unhealthy = self._backend.hold_reason()
        if unhealthy is not None:
            raise RequestError("refused", f"the robot cannot be driven now: {unhealthy}")
        self._to_worker(verb, query)
        return None

    def _to_worker(self, verb: str, query: zenoh.Query) -> None:
        try:
            self._build_requests.put_nowait((verb, query))
        except queue.Full:
            raise RequestError("inbox_full", "too many requests queued") from None

    def _refuse_change(self, verb: str) -> None:
        """RequestError if the controller's state forbids a `verb` change now."""
        mode = self.loop.mode
        if mode == "fault":
            detail = f"the controller is in fault ({self.loop.fault})"
        elif mode == "holding" and verb != "resume":
            detail = "the robot is holding; resume first"
        elif len(self._changes):
            detail = f"another change is pending ({self._describe_pending()})"
        else:
            return
        raise RequestError("refused", detail)

    def _describe_pending(self) -> str:
        queued = self._changes.first
        if queued is None:
            return "none"
        return f"{queued.change.verb} to task {queued.change.task.name!r}"

    def _hold(self) -> Answer:
        """Safe hold: gravity compensation and joint damping; the tank keeps its level."""
        if self.loop.mode == "fault":
            raise RequestError("refused", "the controller is in fault")
        if self.loop.mode == "running":
            pending = self._changes.cancel_pending()
            if pending is not None:
                self._reply(pending.query, False, "cancelled: the robot was told to hold")
            self.loop.hold()
            self._hold_reason = "told to hold"
            self._event("hold", "holding: gravity compensation and damping")
        return Answer(True)

    def _hold_for_the_robot(self, reason: str) -> None:
        """The backend says the robot cannot be driven now (a stale link, a driver that holds
        or reports a fault): the safe hold, until a resume once it is healthy again."""
        pending = self._changes.cancel_pending()
        if pending is not None:
            self._reply(pending.query, False, f"cancelled: the robot's link failed ({reason})")
        self.loop.hold()
        self._hold_reason = f"the robot's link: {reason}"
        detail = f"holding: {reason}"
        self._event("robot_hold", detail)
        _LOG.warning("controller %s: %s", self._robot_id, detail)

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
                body = request_body(verb, query)
                limits = self._robot.joint_limits
                change = build_change(
                    verb, body, self._task, limits, self._period, self._max_contact_force_N
                )
                reply = active_task_reply(self._robot_id, change.task)
                self._changes.submit(QueuedChange(query, change, reply))
            except RequestError as err:
                self._refusals.append(Refusal(query, err.reason, f"{verb}: {err}"))
            except Exception as err:
                _log_failure(f"controller {self._robot_id}: building a {verb} change failed")
                detail = f"{verb}: could not be built (internal error: {type(err).__name__})"
                self._refusals.append(Refusal(query, "internal_error", detail))
            # A query is answered for good only once every reference to it is gone: drop ours
            # now rather than when the next request arrives.
            del item, query

    # -- replies, events, status --------------------------------------------------------------

    def _reply(self, query: zenoh.Query, ok: bool, detail: str) -> None:
        self._outbox.put(Reply(query, ok, detail, self._renew_snapshot()))

    def _renew_snapshot(self) -> StatusSnapshot:
        """A snapshot now, swapped in before the reply that carries it is queued: a status
        query sent after a reply is never answered from an older one."""
        snapshot = self._snapshot()
        self._ports.snapshot = snapshot
        return snapshot

    def _answer_remaining(self) -> None:
        pending = [queued.query for queued in self._changes.clear()]
        pending += [query for _verb, query in self._ports.control_inbox]
        pending += [refusal.query for refusal in self._refusals]
        self._ports.control_inbox.clear()
        self._refusals.clear()
        for query in pending:
            self._reply(query, False, "controller stopping")

    def _event(self, kind: str, detail: str) -> None:
        """Publish an event (rare and small: callers rate-limit the frequent kinds)."""
        self._outbox.put(Event(kind, self._robot_id, self._time_s, detail))

    def timing_report(self) -> dict[str, Any]:
        """Pacing figures of the run so far (paced mode; see `TickPacer.report`), and what the
        link to the robot did (`link`, for a backend that has one)."""
        report = self._pacer.report()
        link = self._backend.link_report()
        if link is not None:
            report["link"] = link
        return report

    def _snapshot(self) -> StatusSnapshot:
        """The status now, as plain values (the tick's thread only)."""
        loop = self.loop
        audit = loop.audit
        verdict = audit.verdict
        backend = self._backend
        return StatusSnapshot(
            robot=self._robot_id,
            mode=loop.mode,
            task=loop.task.name,
            sequence=self._sequence,
            time_s=self._time_s,
            tank_J=loop.energy.tank_J,
            max_passivity_residual_J=max(audit.max_residual_J, 0.0),
            max_residual_drawup_J=audit.max_drawup_J,
            passivity_tolerance_J=audit.tolerance_J,
            passive=verdict.passive,
            verdict_reasons=verdict.reasons,
            rejected_wrenches=self._sessions.rejected_total,
            rejected_commands=self._refused_commands,
            rejects=dict(self._rejects),
            deadline_misses=self._pacer.deadline_misses,
            sessions=tuple(self._sessions.statuses(self._time_s)),
            interaction=self._sessions.interaction(self._time_s),
            pending_change=None if self._changes.pending is None else self._describe_pending(),
            fault=loop.fault,
            hold_reason=self._hold_reason if loop.mode == "holding" else None,
            # Plain values: the protocol's message is made off the tick (`status()`).
            backend_kind=backend.kind,
            backend_model=backend.model_name,
            backend_simulated=backend.simulated,
            backend_problem=backend.hold_reason(),
            backend_link=backend.link_counters(),
            note=self._note,
        )

    def status(self) -> ControllerStatus:
        """The controller's status now (the tick's thread, or after the run)."""
        return self._snapshot().status()

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        self._outbox.close()
        self._ports.close()


def _log_failure(what: str) -> None:
    """Log the exception being handled, as text: a log record that kept the traceback would
    keep its frames, and with them the Zenoh query being answered, whose final message Zenoh
    sends only once the query is freed."""
    _LOG.error("%s\n%s", what, traceback.format_exc())
