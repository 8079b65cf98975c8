"""A typed client of one controller over Zenoh: status, sessions, forces, state, task changes.

    credentials = ZenohCredentials.load(".pds/zenoh/perturber.json")
    link = RobotLink.connect("arm1", ["tcp/127.0.0.1:7447"], credentials)
    with link.open_perturbation(SessionLimits(max_force_N=20)) as push:
        push.send((0.0, 10.0, 0.0, 0.0, 0.0, 0.0))
    for frame in link.states(count=10):
        print(frame.ee_position)

Needs only the base install (no MuJoCo, no pinocchio). Controller errors come back as
`ControllerRefusedError` with the controller's detail; a controller that cannot be reached (or
that refuses the credentials) as `LinkError`.
"""

from __future__ import annotations

import contextlib
import json
import queue
import time
from collections.abc import Iterator
from types import TracebackType
from typing import Any

import zenoh

from pds.clients.zenoh_session import ConnectError, open_session, query_first
from pds.protocol import keys
from pds.protocol.commands import (
    ControllerStatus,
    ControlReply,
    GainsUpdate,
    SessionGrant,
    SessionLimits,
    SessionStatus,
)
from pds.protocol.state_wire import StateFrame, WrenchSigner, decode_state, encode_wrench
from pds.protocol.task import TaskSpec
from pds.protocol.transport import ZenohCredentials

QUERY_TIMEOUT_S = 10.0
"""Longer than a change may wait in the controller for the tank (5 s)."""


class LinkError(RuntimeError):
    """The controller could not be reached or answered nonsense."""


class ControllerRefusedError(RuntimeError):
    """The controller answered ok=false; `detail` says why."""

    def __init__(self, verb: str, detail: str | None) -> None:
        self.verb = verb
        self.detail = detail or "(no detail)"
        super().__init__(f"{verb}: {self.detail}")


class PerturbationSession:
    """An open perturbation session, owned by this client: `send` signed wrenches; closing it
    (or leaving the `with`) stops them at once, and a process that dies stops them through the
    controller's watchdog.

    Attributes:
        grant: The session's capability (its id and key: keep the key to yourself).
    """

    def __init__(self, link: RobotLink, grant: SessionGrant) -> None:
        self._link = link
        self.grant = grant
        self._signer = WrenchSigner(grant.key, link.robot, grant.session)
        self._publisher = link.session.declare_publisher(
            grant.wrench_key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._sequence = 0
        self._closed = False

    @property
    def name(self) -> str:
        """The session's id."""
        return self.grant.session

    @property
    def limits(self) -> SessionLimits:
        return self.grant.limits

    def send(self, wrench: tuple[float, ...]) -> None:
        """Apply (fx, fy, fz [N], mx, my, mz [N m]), world axes, until the next send."""
        self._sequence += 1
        self._publisher.put(encode_wrench(self._sequence, time.time(), wrench, self._signer))

    def status(self) -> SessionStatus:
        """This session as the controller sees it (work done, budget left, state)."""
        reply = self._link.request("session", self._owner_request("inspect"))
        if reply.session is None:
            raise LinkError("session: the reply carried no session status")
        return reply.session

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._publisher.undeclare()
        self._link.request("session", self._owner_request("close"))

    def _owner_request(self, action: str) -> dict[str, str]:
        return {"action": action, "session": self.grant.session, "key": self.grant.key}

    def __enter__(self) -> PerturbationSession:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


class RobotLink:
    """One robot's controller, reached over an open Zenoh session."""

    def __init__(self, robot: str, session: zenoh.Session, owns_session: bool = False) -> None:
        self.robot = keys.check_robot_id(robot)
        self.session = session
        self._owns_session = owns_session

    @classmethod
    def connect(
        cls, robot: str, endpoints: list[str], credentials: ZenohCredentials | None = None
    ) -> RobotLink:
        """Open a Zenoh session to `endpoints` as `credentials` (None: without authentication,
        for a trusted bench) and link to `robot` on it; LinkError if no endpoint takes it."""
        try:
            session = open_session([], endpoints, credentials, client=True)
        except ConnectError as err:
            raise LinkError(str(err)) from err
        return cls(robot, session, owns_session=True)

    def close(self) -> None:
        if self._owns_session:
            self.session.close()

    def __enter__(self) -> RobotLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- requests -----------------------------------------------------------------------------

    def request(self, verb: str, body: dict[str, Any] | None = None) -> ControlReply:
        """Send a control request; ControllerRefusedError if the controller says no."""
        payload = json.dumps(body).encode() if body is not None else None
        answer, errors = query_first(
            self.session,
            keys.control(self.robot, verb),
            ControlReply.model_validate_json,
            payload,
            QUERY_TIMEOUT_S,
        )
        if answer is None:
            why = f" ({errors[0]})" if errors else ""
            raise LinkError(
                f"{verb}: no controller {self.robot!r} answered{why}; is it running, and may "
                "these credentials use this verb?"
            )
        if not answer.ok:
            raise ControllerRefusedError(verb, answer.detail)
        return answer

    def status(self) -> ControllerStatus:
        status = self.request("status").status
        if status is None:
            raise LinkError("status: the reply carried no status")
        return status

    def hold(self) -> ControlReply:
        return self.request("hold")

    def resume(self) -> ControlReply:
        return self.request("resume")

    def switch_task(self, task: TaskSpec) -> ControlReply:
        """Switch to `task` (waits until the controller has made or refused the switch)."""
        return self.request("task", {"task": task.model_dump()})

    def update_gains(self, update: GainsUpdate) -> ControlReply:
        return self.request("gains", update.model_dump(exclude_none=True))

    def open_perturbation(
        self, limits: SessionLimits | None = None, label: str = ""
    ) -> PerturbationSession:
        """Open a perturbation session that this client owns."""
        body = {
            "action": "open",
            "limits": (limits or SessionLimits()).model_dump(),
            "label": label,
        }
        grant = self.request("session", body).grant
        if grant is None:
            raise LinkError("session: the controller accepted the open but sent no grant")
        return PerturbationSession(self, grant)

    # -- streams ------------------------------------------------------------------------------

    def states(
        self, count: int | None = None, decimated: bool = True, timeout_s: float = 5.0
    ) -> Iterator[StateFrame]:
        """State frames as they arrive (the 50 Hz stream unless `decimated` is False)."""
        frames: queue.Queue[bytes] = queue.Queue(maxsize=1000)

        def on_sample(sample: zenoh.Sample) -> None:
            # A slow reader loses frames; the controller never waits for it.
            with contextlib.suppress(queue.Full):
                frames.put_nowait(sample.payload.to_bytes())

        key = keys.state_decimated(self.robot) if decimated else keys.state(self.robot)
        subscriber = self.session.declare_subscriber(key, on_sample)
        try:
            received = 0
            while count is None or received < count:
                try:
                    payload = frames.get(timeout=timeout_s)
                except queue.Empty:
                    raise LinkError(
                        f"state: no frame from {self.robot!r} for {timeout_s:g} s"
                    ) from None
                received += 1
                yield decode_state(payload)
        finally:
            subscriber.undeclare()
