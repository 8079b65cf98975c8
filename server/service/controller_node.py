"""`pds controller`: one robot's 1 kHz control loop as a Zenoh node.

The loop owns its process. Zenoh callbacks only append to bounded deques; the loop drains them
at the start of a tick. Each tick:

1. apply queued control requests (status, session open/close) and wrench messages;
2. read the backend; a non-finite state or a backend error → fault: safe hold (gravity
   compensation and joint damping) and an event;
3. kinematics, controller, energy audit (the sessions' forces are the ports);
4. write torques and the summed session wrench, step (lockstep) or wait for the period (paced);
5. publish the state frame (every tick) and the decimated frame, without blocking.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from typing import Any, Literal

import numpy as np
import zenoh
from pydantic import TypeAdapter, ValidationError

from pds.protocol import keys
from pds.protocol.commands import (
    CloseSession,
    ControllerStatus,
    ControlReply,
    OpenSession,
    SessionRequest,
    as_json,
    parse_json_object,
)
from pds.protocol.errors import format_validation_error
from pds.protocol.state_wire import StateEncoder
from pds.protocol.task import TaskSpec
from pds.server.control.factory import build_controller
from pds.server.control.robot_model import FloatArray, RobotModel
from pds.server.runtime.energy_audit import EnergyAudit
from pds.server.runtime.lockstep import start_configuration
from pds.server.service.wrench_sessions import SessionTable
from pds.sim_backend.backend import Backend
from pds.sim_backend.errors import BackendError

_LOG = logging.getLogger(__name__)

HOLD_DAMPING_NMS_PER_RAD = 5.0
"""Joint damping of the safe hold [N·m·s/rad]."""
MAX_CONTROL_REQUESTS_PER_TICK = 4
_SESSION_ADAPTER: TypeAdapter[OpenSession | CloseSession] = TypeAdapter(SessionRequest)
_MODE_CODES = {"running": 0, "holding": 1, "fault": 2}


def open_session(listen: list[str], connect: list[str]) -> zenoh.Session:
    """A Zenoh peer on the given endpoints, multicast scouting off (explicit topology)."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(config)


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
        backend.reset(start_configuration(robot, task.start))
        self._audit = EnergyAudit()
        self._sessions = SessionTable()
        self._encoder = StateEncoder(robot.dof)
        self._mode: Literal["running", "holding", "fault"] = "running"
        self._fault: str | None = None
        self._sequence = 0
        self._time_s = 0.0
        self._deadline_misses = 0
        self._rejected_commands = 0
        self._last_event_s: dict[str, float] = {}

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
        self._event_pub = session.declare_publisher(keys.events(robot_id))
        self._wrench_sub = session.declare_subscriber(keys.wrench_all(robot_id), self._on_wrench)
        self._queryables = [
            session.declare_queryable(keys.control(robot_id, verb), self._queued(verb))
            for verb in ("status", "session")
        ]
        self._alive = session.liveliness().declare_token(keys.alive(robot_id))

    # -- Zenoh callbacks: enqueue only --------------------------------------------------------

    def _on_wrench(self, sample: zenoh.Sample) -> None:
        self._wrench_inbox.append((str(sample.key_expr), sample.payload.to_bytes()))

    def _queued(self, verb: str) -> Any:
        def enqueue(query: zenoh.Query) -> None:
            self._control_inbox.append((verb, query))

        return enqueue

    # -- the loop -----------------------------------------------------------------------------

    def run(self, stop: threading.Event, seconds: float | None = None) -> None:
        """Tick until `stop` is set (or `seconds` of controller time have passed)."""
        ticks = None if seconds is None else round(seconds / self._period)
        clock = time.perf_counter
        next_deadline = clock()
        previous_q: FloatArray | None = None
        previous_jacobian: FloatArray | None = None
        previous_external = np.zeros(self._robot.dof)
        applied: list[Any] = []
        try:
            while not stop.is_set() and (ticks is None or self._sequence < ticks):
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
                port_work = 0.0
                if previous_q is not None and previous_jacobian is not None:
                    displacement = q - previous_q
                    port_work = float(previous_external @ displacement)
                    for name in self._sessions.account(
                        applied, previous_jacobian @ displacement, now
                    ):
                        self._event("session_exhausted", f"session {name}: energy budget spent")

                torque = self._controller.compute(
                    kin, q, dq, self._robot.gravity_potential(q), now
                ).torque
                kinetic = 0.5 * float(dq @ kin.mass_matrix @ dq)
                sample = self._audit.record(kinetic, self._controller.energy_state(), port_work)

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
                    next_deadline += self._period
                    next_deadline = self._wait_until(next_deadline)
        finally:
            self._answer_remaining()

    def _wait_until(self, deadline: float) -> float:
        """Sleep, then spin, until `deadline`; a tick later than one period is a miss."""
        now = time.perf_counter()
        if now > deadline + self._period:
            self._deadline_misses += 1
            return now  # resynchronise instead of bursting to catch up
        if deadline - now > 3e-4:
            time.sleep(deadline - now - 3e-4)
        while time.perf_counter() < deadline:
            pass
        return deadline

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
            pass

    # -- control requests ---------------------------------------------------------------------

    def _drain_control(self, now_s: float) -> None:
        for _ in range(min(MAX_CONTROL_REQUESTS_PER_TICK, len(self._control_inbox))):
            verb, query = self._control_inbox.popleft()
            reply = self._handle(verb, query, now_s)
            query.reply(query.key_expr, as_json(reply))

    def _handle(self, verb: str, query: zenoh.Query, now_s: float) -> ControlReply:
        if verb == "status":
            return ControlReply(ok=True, status=self.status())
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

    def _answer_remaining(self) -> None:
        while self._control_inbox:
            _verb, query = self._control_inbox.popleft()
            query.reply(
                query.key_expr,
                as_json(ControlReply(ok=False, detail="controller stopping", status=self.status())),
            )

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

    def status(self) -> ControllerStatus:
        """The controller's status now."""
        energy = self._controller.energy_state()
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
            rejected_commands=self._rejected_commands,
            deadline_misses=self._deadline_misses,
            sessions=self._sessions.statuses(self._time_s),
            fault=self._fault,
        )

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        self._alive.undeclare()
        for queryable in self._queryables:
            queryable.undeclare()
        self._wrench_sub.undeclare()
        for publisher in (self._state_pub, self._viz_pub, self._event_pub):
            publisher.undeclare()


def _quaternion_wxyz(rotation: FloatArray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix (Shepperd's method, numerically stable)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        return (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    i = int(np.argmax(np.diag(m)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
    q = [0.0, 0.0, 0.0, 0.0]
    q[0] = (m[k, j] - m[j, k]) / s
    q[i + 1] = 0.25 * s
    q[j + 1] = (m[j, i] + m[i, j]) / s
    q[k + 1] = (m[k, i] + m[i, k]) / s
    return (q[0], q[1], q[2], q[3])
