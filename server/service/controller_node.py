"""`pds controller`: one robot's 1 kHz control loop as a Zenoh node.

The loop owns its process. Zenoh callbacks only append to bounded deques; the loop drains them
at the start of a tick. Each tick:

1. apply queued control requests (status, sessions, hold) and wrench messages;
2. read the backend; a non-finite state or a backend error → fault: safe hold (gravity
   compensation and joint damping) and an event;
3. kinematics; a ready task switch, gain change or resume is made once the tank can pay the
   storage it adds (else it waits, up to SWITCH_WAIT_S); controller (or the safe hold);
   energy audit (the sessions' forces are the ports);
4. write torques and the summed session wrench, step (lockstep) or wait for the period (paced);
5. publish the state frame (every tick) and the decimated frame, without blocking.

Task switches, gain changes and resumes are validated and built in a worker thread (a large
LPV model is slow to parse and to precompute), never in the tick.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pinocchio as pin
import zenoh
from pydantic import TypeAdapter, ValidationError

from pds.protocol import keys
from pds.protocol.commands import (
    SWITCH_WAIT_S,
    ActiveTask,
    CloseSession,
    ControllerStatus,
    ControlReply,
    GainsUpdate,
    OpenSession,
    SessionRequest,
    as_json,
    parse_json_object,
)
from pds.protocol.errors import format_validation_error
from pds.protocol.state_wire import StateEncoder
from pds.protocol.task import PassiveDSControllerSpec, TaskSpec, parse_task
from pds.server.control.factory import build_controller
from pds.server.control.passive_ds import PassiveDSController
from pds.server.control.robot_model import FloatArray, RobotKinematics, RobotModel
from pds.server.control.task_space import EnergyState, TaskSpaceController
from pds.server.runtime.energy_audit import EnergyAudit
from pds.server.runtime.lockstep import start_configuration
from pds.server.service.pacing import TickPacer
from pds.server.service.wrench_sessions import SessionTable
from pds.sim_backend.backend import Backend
from pds.sim_backend.errors import BackendError

_LOG = logging.getLogger(__name__)

HOLD_DAMPING_NMS_PER_RAD = 5.0
"""Joint damping of the safe hold [N·m·s/rad]."""
MAX_CONTROL_REQUESTS_PER_TICK = 4
_SESSION_ADAPTER: TypeAdapter[OpenSession | CloseSession] = TypeAdapter(SessionRequest)
_MODE_CODES = {"running": 0, "holding": 1, "fault": 2}
# Kept in the tank beyond a change's cost, for the discretisation of the first period [J].
_CHANGE_MARGIN_J = 1e-3


@dataclass
class _Change:
    """A task switch, gain change or resume, built and waiting to be made."""

    verb: str
    query: zenoh.Query
    task: TaskSpec
    controller: TaskSpaceController
    task_reply: bytes
    deadline_s: float = float("inf")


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
    ) -> None:
        self._robot_id = keys.check_robot_id(robot_id)
        self._task = task
        self._backend = backend
        self._robot = robot
        self._paced = paced
        self._decimation = decimation
        self._period = backend.period_s
        self._controller = build_controller(task, robot.tau_max, self._period)
        self._active_task_reply = _active_task_reply(robot_id, task)
        backend.reset(start_configuration(robot, task.start))
        self._audit = EnergyAudit()
        self._sessions = SessionTable()
        self._encoder = StateEncoder(robot.dof)
        self._mode: Literal["running", "holding", "fault"] = "running"
        self._fault: str | None = None
        self._sequence = 0
        self._time_s = 0.0
        self._pacer = TickPacer(self._period)
        self._rejected_commands = 0
        self._rejected_by_worker = 0
        self._last_event_s: dict[str, float] = {}
        self._hold_energy: EnergyState | None = None
        self._pending: _Change | None = None
        self._ready: deque[_Change] = deque()
        self._build_requests: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue(16)
        self._worker = threading.Thread(target=self._build_changes, daemon=True)
        self._worker.start()

        # Filled by Zenoh's threads, drained by the loop. deque.append is atomic.
        self._wrench_inbox: deque[tuple[str, bytes]] = deque(maxlen=10_000)
        self._control_inbox: deque[tuple[str, zenoh.Query]] = deque(maxlen=256)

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

    # -- Zenoh callbacks: enqueue only --------------------------------------------------------

    def _on_wrench(self, sample: zenoh.Sample) -> None:
        self._wrench_inbox.append((str(sample.key_expr), sample.payload.to_bytes()))

    def _on_active_task(self, query: zenoh.Query) -> None:
        # Read-only and prebuilt: the reply is an immutable bytes object the tick swaps whole.
        query.reply(query.key_expr, self._active_task_reply)

    def _queued(self, verb: str) -> Any:
        def enqueue(query: zenoh.Query) -> None:
            self._control_inbox.append((verb, query))

        return enqueue

    # -- the loop -----------------------------------------------------------------------------

    def run(self, stop: threading.Event, seconds: float | None = None) -> None:
        """Tick until `stop` is set (or `seconds` of controller time have passed)."""
        ticks = None if seconds is None else round(seconds / self._period)
        if self._paced:
            self._pacer.start()
        previous_q: FloatArray | None = None
        previous_jacobian: FloatArray | None = None
        previous_external = np.zeros(self._robot.dof)
        applied: list[Any] = []
        try:
            while not stop.is_set() and (ticks is None or self._sequence < ticks):
                if self._paced:
                    self._pacer.tick_started()
                now = self._sequence * self._period
                self._time_s = now
                self._drain_control(now)
                self._drain_wrenches(now)
                try:
                    state = self._backend.read_state()
                    q, dq = state.q, state.dq
                    if not (np.isfinite(q).all() and np.isfinite(dq).all()):
                        raise BackendError("non-finite joint state from the backend")
                except BackendError as err:
                    self._enter_fault(str(err))
                    break
                kin = self._robot.compute(q, dq)
                self._advance_change(kin, q, now)
                port_work = 0.0
                if previous_q is not None and previous_jacobian is not None:
                    displacement = q - previous_q
                    port_work = float(previous_external @ displacement)
                    for name in self._sessions.account(
                        applied, previous_jacobian @ displacement, now
                    ):
                        self._event("session_exhausted", f"session {name}: energy budget spent")

                if self._hold_energy is None:
                    torque = self._controller.compute(
                        kin, q, dq, self._robot.gravity_potential(q), now
                    ).torque
                    energy = self._controller.energy_state()
                else:
                    torque = kin.gravity_torque - HOLD_DAMPING_NMS_PER_RAD * dq
                    energy = self._hold_energy
                kinetic = 0.5 * float(dq @ kin.mass_matrix @ dq)
                sample = self._audit.record(kinetic, energy, port_work)

                applied = self._sessions.wrenches(now)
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
                previous_q, previous_jacobian = q, kin.jacobian

                frame = self._encoder.encode(
                    self._sequence,
                    now,
                    _MODE_CODES[self._mode],
                    self._sessions.rejected_total,
                    (
                        q,
                        dq,
                        torque,
                        kin.position,
                        _quaternion_wxyz(kin.rotation),
                        kin.twist,
                        wrench,
                        (
                            sample.tank_J,
                            sample.kinetic_J,
                            sample.potential_J,
                            sample.storage_J,
                            sample.supplied_J,
                            sample.dissipated_J,
                            sample.residual_J,
                            self._audit.tolerance_J,
                        ),
                    ),
                )
                self._state_pub.put(frame)
                if self._sequence % self._decimation == 0:
                    self._viz_pub.put(frame)
                self._sequence += 1
                if self._paced:
                    self._pacer.wait_for_next_tick()
        finally:
            self._build_requests.put(None)
            self._answer_remaining()

    def _enter_fault(self, reason: str) -> None:
        """Fault: hold with gravity compensation and damping if the backend still takes it."""
        self._mode = "fault"
        self._fault = reason
        self._event("fault", reason)
        _LOG.error("controller %s: fault: %s", self._robot_id, reason)
        try:
            state = self._backend.read_state()
            if np.isfinite(state.q).all() and np.isfinite(state.dq).all():
                kin = self._robot.compute(state.q, state.dq)
                self._backend.write_torques(
                    kin.gravity_torque - HOLD_DAMPING_NMS_PER_RAD * state.dq
                )
            self._backend.apply_external_wrench(np.zeros(6))
        except BackendError:
            pass  # the backend refuses even the hold: nothing more can be commanded

    # -- control requests ---------------------------------------------------------------------

    def _drain_control(self, now_s: float) -> None:
        for _ in range(min(MAX_CONTROL_REQUESTS_PER_TICK, len(self._control_inbox))):
            verb, query = self._control_inbox.popleft()
            reply = self._handle(verb, query, now_s)
            if reply is not None:
                query.reply(query.key_expr, as_json(reply))

    def _handle(self, verb: str, query: zenoh.Query, now_s: float) -> ControlReply | None:
        """The reply, or None when the request went on to the worker (which replies)."""
        if verb == "status":
            return ControlReply(ok=True, status=self.status())
        if verb == "hold":
            return self._hold()
        if verb in ("task", "gains", "resume"):
            refusal = self._refuse_change(verb)
            if refusal is not None:
                self._rejected_commands += 1
                return ControlReply(ok=False, detail=refusal, status=self.status())
            if verb == "resume" and self._mode == "running":
                return ControlReply(ok=True, detail="already running", status=self.status())
            try:
                self._build_requests.put_nowait((verb, query))
            except queue.Full:
                self._rejected_commands += 1
                return ControlReply(
                    ok=False, detail=f"{verb}: too many requests queued", status=self.status()
                )
            return None
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            request = _SESSION_ADAPTER.validate_python(parse_json_object(payload))
        except ValidationError as err:
            self._rejected_commands += 1
            return ControlReply(ok=False, detail=format_validation_error(err), status=self.status())
        except ValueError as err:
            self._rejected_commands += 1
            return ControlReply(ok=False, detail=str(err), status=self.status())
        if isinstance(request, OpenSession):
            self._sessions.open(request.session, request.limits, now_s)
            self._event("session_opened", request.session)
        elif not self._sessions.close(request.session):
            self._rejected_commands += 1
            return ControlReply(
                ok=False,
                detail=f"session: no open session {request.session!r}",
                status=self.status(),
            )
        else:
            self._event("session_closed", request.session)
        return ControlReply(ok=True, status=self.status())

    def _refuse_change(self, verb: str) -> str | None:
        if self._mode == "fault":
            return f"{verb}: the controller is in fault ({self._fault})"
        if self._mode == "holding" and verb != "resume":
            return f"{verb}: the robot is holding; resume first"
        if self._pending is not None or self._ready:
            return f"{verb}: another change is pending ({self._describe_pending()})"
        return None

    def _describe_pending(self) -> str:
        change = self._pending or (self._ready[0] if self._ready else None)
        return "none" if change is None else f"{change.verb} to task {change.task.name!r}"

    def _hold(self) -> ControlReply:
        """Safe hold: gravity compensation and joint damping; the tank keeps its level."""
        if self._mode == "fault":
            self._rejected_commands += 1
            return ControlReply(
                ok=False, detail="hold: the controller is in fault", status=self.status()
            )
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

    def _build_changes(self) -> None:
        """Worker thread: validate and build what task/gains/resume requests ask for."""
        while (item := self._build_requests.get()) is not None:
            self._build_change(*item)
            # A query is answered for good only once every reference to it is gone: drop ours
            # now rather than when the next request arrives.
            del item

    def _build_change(self, verb: str, query: zenoh.Query) -> None:
        try:
            body = parse_json_object(query.payload.to_bytes() if query.payload else b"")
            if verb == "task":
                unknown = set(body) - {"task"}
                if "task" not in body or unknown:
                    raise ValueError('task: expected {"task": <task>} and nothing else')
                task = parse_task(body["task"])
            elif verb == "gains":
                task = with_gains(self._task, GainsUpdate.model_validate(body))
            else:
                task = self._task
            controller = build_controller(task, self._robot.tau_max, self._period)
            # JSON of a large model is slow: made here, swapped in by the tick when it switches.
            task_reply = _active_task_reply(self._robot_id, task)
        except ValidationError as err:
            self._rejected_by_worker += 1
            self._reply(query, False, f"{verb}: {format_validation_error(err)}")
            return
        except ValueError as err:
            self._rejected_by_worker += 1
            message = str(err)
            self._reply(query, False, message if message.startswith(verb) else f"{verb}: {message}")
            return
        self._ready.append(_Change(verb, query, task, controller, task_reply))

    def _advance_change(self, kin: RobotKinematics, q: FloatArray, now_s: float) -> None:
        """Make the pending change once the tank can pay the storage it adds."""
        if self._pending is None:
            if not self._ready:
                return
            self._pending = self._ready.popleft()
            self._pending.deadline_s = now_s + SWITCH_WAIT_S
        change = self._pending
        new_potential = change.controller.potential_at(kin, q, now_s)
        if self._hold_energy is not None:
            cost = new_potential
            level = self._hold_energy.tank_J
            if cost + _CHANGE_MARGIN_J > level and isinstance(
                change.controller, PassiveDSController
            ):
                # Far from the attractor after a hold the task's potential can exceed the
                # tank: resume with a λ_1 the tank affords; it climbs back as the arm closes in.
                budget = max(level - 2 * _CHANGE_MARGIN_J, 0.0)
                cost = change.controller.fit_potential(kin, q, now_s, budget)
        else:
            cost = new_potential - self._controller.potential_at(kin, q, now_s)
            level = self._controller.energy_state().tank_J
        if cost <= 0.0 or cost + _CHANGE_MARGIN_J <= level:
            if self._hold_energy is not None:
                change.controller.resume_from(self._controller, max(cost, 0.0))
                self._hold_energy = None
                self._mode = "running"
            else:
                change.controller.take_over_from(self._controller)
            self._controller = change.controller
            self._task = change.task
            self._active_task_reply = change.task_reply
            self._pending = None
            detail = f"{change.verb}: task {change.task.name!r} active, {cost:.3f} J paid"
            self._event("task_switched" if change.verb != "resume" else "resume", detail)
            self._reply(change.query, True, detail)
        elif now_s >= change.deadline_s:
            self._pending = None
            self._rejected_commands += 1
            detail = (
                f"{change.verb}: refused, it would add {cost:.3f} J to the storage and the tank "
                f"holds {level:.3f} J (waited {SWITCH_WAIT_S:g} s for it to afford the change)"
            )
            self._event("change_refused", detail)
            self._reply(change.query, False, detail)

    def _reply(self, query: zenoh.Query, ok: bool, detail: str) -> None:
        query.reply(
            query.key_expr, as_json(ControlReply(ok=ok, detail=detail, status=self.status()))
        )

    def _answer_remaining(self) -> None:
        pending = [c.query for c in ([self._pending] if self._pending else []) + list(self._ready)]
        pending += [query for _verb, query in self._control_inbox]
        self._control_inbox.clear()
        self._ready.clear()
        self._pending = None
        for query in pending:
            self._reply(query, False, "controller stopping")

    def _drain_wrenches(self, now_s: float) -> None:
        inbox = self._wrench_inbox
        while inbox:
            key, payload = inbox.popleft()
            session = keys.session_of(key)
            reason = (
                "malformed key"
                if session is None
                else self._sessions.receive(session, payload, now_s)
            )
            if reason is not None:
                self._event("wrench_rejected", f"{key}: {reason}", rate_limit_s=1.0)

    def _event(self, kind: str, detail: str, rate_limit_s: float = 0.0) -> None:
        """Publish an event (rare and small; rate-limited per kind where asked)."""
        last = self._last_event_s.get(kind)
        if rate_limit_s and last is not None and self._time_s - last < rate_limit_s:
            return
        self._last_event_s[kind] = self._time_s
        self._event_pub.put(
            json.dumps(
                {"type": kind, "robot": self._robot_id, "time_s": self._time_s, "detail": detail}
            ).encode()
        )

    def timing_report(self) -> dict[str, Any]:
        """Pacing figures of the run so far (paced mode; see `TickPacer.report`)."""
        return self._pacer.report()

    def status(self) -> ControllerStatus:
        """The controller's status now."""
        energy = self._hold_energy or self._controller.energy_state()
        return ControllerStatus(
            robot=self._robot_id,
            mode=self._mode,
            task=self._task.name,
            sequence=self._sequence,
            time_s=self._time_s,
            tank_J=energy.tank_J,
            max_passivity_residual_J=max(self._audit.max_residual_J, 0.0),
            passivity_tolerance_J=self._audit.tolerance_J,
            rejected_wrenches=self._sessions.rejected_total,
            rejected_commands=self._rejected_commands + self._rejected_by_worker,
            deadline_misses=self._pacer.deadline_misses,
            sessions=self._sessions.statuses(self._time_s),
            pending_change=None if self._pending is None else self._describe_pending(),
            fault=self._fault,
        )

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        self._alive.undeclare()
        for queryable in (*self._queryables, self._task_queryable):
            queryable.undeclare()
        self._wrench_sub.undeclare()
        for publisher in (self._state_pub, self._viz_pub, self._event_pub):
            publisher.undeclare()


def _active_task_reply(robot_id: str, task: TaskSpec) -> bytes:
    return ActiveTask(robot=robot_id, task=task).model_dump_json().encode()


def _quaternion_wxyz(rotation: FloatArray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix."""
    quaternion = pin.Quaternion(rotation)
    return (quaternion.w, quaternion.x, quaternion.y, quaternion.z)
