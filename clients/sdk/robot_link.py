"""A typed client of one controller over Zenoh: status, sessions, forces, state, task changes.

    credentials = ZenohCredentials.load(".pds/zenoh/perturber.json")
    link = RobotLink.connect("arm1", ["tcp/127.0.0.1:7447"], credentials)
    with link.open_perturbation(SessionLimits(max_force_N=20)) as push:
        push.send((0.0, 10.0, 0.0, 0.0, 0.0, 0.0))
    for frame in link.states(count=10):
        print(frame.ee_position)

Needs only the base install (no MuJoCo, no pinocchio). Errors are the fleet client's
(`pds.clients.sdk.fleet`): `ControllerRefusedError` with the controller's detail, and the other
`LinkError`s for a controller that cannot be reached, refuses the credentials, answers nonsense
or publishes another wire version (checked on connect).
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Generator
from types import TracebackType
from typing import Any

import zenoh

from pds.clients.sdk.fleet import (
    QUERY_TIMEOUT_S,
    ControllerRefusedError,
    InvalidReplyError,
    LinkError,
    RobotUnreachableError,
    WireVersionError,
    identity_of,
    query,
)
from pds.clients.sdk.zenoh_session import ConnectError, open_session
from pds.protocol import keys
from pds.protocol.commands import (
    ControllerStatus,
    ControlReply,
    GainsUpdate,
    SessionGrant,
    SessionLimits,
    SessionStatus,
)
from pds.protocol.sealing import KeyOpener, SealError, session_proof
from pds.protocol.state_wire import (
    StateFrame,
    WireError,
    WrenchSigner,
    decode_state,
    encode_wrench,
)
from pds.protocol.task import TaskSpec
from pds.protocol.transport import ZenohCredentials, ZenohMode, ZenohTls

__all__ = [
    "ControllerRefusedError",
    "LinkError",
    "PerturbationSession",
    "RobotLink",
    "WireVersionError",
]

STATES_KEPT = 20
"""Unread frames `RobotLink.states` keeps for a reader that falls behind: the newest (0.4 s of
the 50 Hz stream, 20 ms of the full-rate one); older ones are dropped."""
CONNECT_TIMEOUT_S = 5.0
"""How long `RobotLink.connect` waits for the controller's first state frame [s]."""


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

    def send(self, wrench: tuple[float, ...], energy_in_J: float | None = None) -> None:
        """Apply (fx, fy, fz [N], mx, my, mz [N m]), world axes, until the next send. A two-port
        client (a session opened with passivity "observe" or "enforce") reports the energy its
        side has put in so far [J], never decreasing."""
        self._sequence += 1
        self._publisher.put(
            encode_wrench(self._sequence, time.time(), wrench, self._signer, energy_in_J)
        )

    def status(self) -> SessionStatus:
        """This session as the controller sees it (work done, budget left, state)."""
        reply = self._link.request("session", self._owner_request("inspect"))
        if reply.session is None:
            raise InvalidReplyError("session: the reply carried no session status")
        return reply.session

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._publisher.undeclare()
        self._link.request("session", self._owner_request("close"))

    def _owner_request(self, action: str) -> dict[str, str]:
        """The owner's request: the key proven, never sent (`session_proof`)."""
        grant = self.grant
        proof = session_proof(grant.key, action, self._link.robot, grant.session)
        return {"action": action, "session": grant.session, "proof": proof}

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

    def __init__(
        self,
        robot: str,
        session: zenoh.Session,
        owns_session: bool = False,
        identity: str = keys.ANONYMOUS_IDENTITY,
    ) -> None:
        self.robot = keys.check_robot_id(robot)
        self.session = session
        self._owns_session = owns_session
        self.identity = identity
        """Who the session verb asks as (the session's Zenoh user)."""
        self.query_timeout_s = QUERY_TIMEOUT_S
        """How long a control request waits for its reply [s]: `QUERY_TIMEOUT_S`, plus a
        relay's round trip when the link goes through one (`follow_relay_delay`)."""

    @classmethod
    def connect(
        cls,
        robot: str,
        endpoints: list[str],
        credentials: ZenohCredentials | None = None,
        timeout_s: float = CONNECT_TIMEOUT_S,
        mode: ZenohMode = "peer",
        tls: ZenohTls | None = None,
    ) -> RobotLink:
        """Open a Zenoh session to `endpoints` as `credentials` (None: without authentication,
        for a trusted bench) and link to `robot` on it, once its first state frame says it
        speaks this client's wire version. RobotUnreachableError if no endpoint takes the
        session or no frame comes within `timeout_s`; WireVersionError for another version.
        `mode`: "client" through a router; `tls`: for `tls/` endpoints."""
        try:
            session = open_session([], endpoints, credentials, client=True, mode=mode, tls=tls)
        except ConnectError as err:
            raise RobotUnreachableError(str(err)) from err
        link = cls(robot, session, owns_session=True, identity=identity_of(credentials))
        try:
            link.check_wire_version(timeout_s)
            link.follow_relay_delay()
        except LinkError:
            link.close()
            raise
        return link

    def follow_relay_delay(self) -> float:
        """If a `pds relay` sits on this session's path, wait for replies as long as its
        impairment may take on top of `QUERY_TIMEOUT_S`: its upstream and downstream delays
        with three jitters each. A request through a relay delaying 5 s each way was given up
        after 10 s, while the controller had done what it asked (issue 29). Returns the
        timeout now [s]; without a relay (no one answers its key, at once) it is unchanged."""
        from pds.clients.sdk.relay_client import RelayUnreachableError, ask_relay
        from pds.protocol.relay_wire import RelayStatus

        try:
            reply = ask_relay(self.session, timeout_s=2.0)
        except RelayUnreachableError:
            return self.query_timeout_s
        status = reply.status
        if isinstance(status, RelayStatus):
            round_trip = sum(
                direction.spec.delay_s + 3.0 * direction.spec.jitter_s
                for direction in (status.upstream, status.downstream)
            )
            self.query_timeout_s = QUERY_TIMEOUT_S + round_trip
        return self.query_timeout_s

    def check_wire_version(self, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
        """Wait for one frame of the robot's 50 Hz stream and check its wire version.

        WireVersionError, naming both versions, if the controller speaks another one;
        RobotUnreachableError if no frame comes within `timeout_s`."""
        stream = self.states(count=1, timeout_s=timeout_s)
        try:
            next(stream)  # decodes only a frame of this client's version (STATE_VERSION)
        except WireError as err:
            if err.reason != "version":
                raise InvalidReplyError(f"state: {err}") from err
            raise WireVersionError(
                f"controller {self.robot!r} publishes another wire version than this client "
                f"reads ({err}); use a pds of the controller's version"
            ) from err
        except LinkError as err:
            raise RobotUnreachableError(
                f"{err}: is controller {self.robot!r} running, and reachable with these "
                "credentials?"
            ) from err
        finally:
            stream.close()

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
        reply = query(
            self.session,
            self.robot,
            verb,
            keys.control(self.robot, verb, self.identity),
            ControlReply.model_validate_json,
            payload,
            self.query_timeout_s,
        )
        if not reply.ok:
            raise ControllerRefusedError(verb, reply.detail, reply)
        return reply

    def status(self) -> ControllerStatus:
        status = self.request("status").status
        if status is None:
            raise InvalidReplyError("status: the reply carried no status")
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
        opener = KeyOpener()
        body = {
            "action": "open",
            "limits": (limits or SessionLimits()).model_dump(),
            "label": label,
            "seal_to": opener.public_key,
        }
        sealed = self.request("session", body).grant
        if sealed is None:
            raise InvalidReplyError("session: the controller accepted the open but sent no grant")
        try:
            grant = sealed.open(opener, self.robot)
        except SealError as err:
            raise InvalidReplyError(f"session: {err}") from err
        return PerturbationSession(self, grant)

    # -- streams ------------------------------------------------------------------------------

    def states(
        self,
        count: int | None = None,
        decimated: bool = True,
        timeout_s: float = 5.0,
        keep: int = STATES_KEPT,
    ) -> Generator[StateFrame, None, None]:
        """State frames as they arrive (the 50 Hz stream unless `decimated` is False).

        A reader that falls behind gets the newest frames: of those it has not read, the
        newest `keep` are kept and older ones dropped (the controller never waits for a
        reader). RobotUnreachableError when no frame comes for `timeout_s`; WireError for a
        frame that does not decode (another wire version: reason "version")."""
        if keep < 1:
            raise ValueError(f"keep: at least 1 frame, got {keep}")
        frames: deque[bytes] = deque(maxlen=keep)
        arrived = threading.Condition()

        def on_sample(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            with arrived:
                frames.append(payload)  # a full deque drops its oldest
                arrived.notify()

        key = keys.state_decimated(self.robot) if decimated else keys.state(self.robot)
        subscriber = self.session.declare_subscriber(key, on_sample)
        try:
            received = 0
            while count is None or received < count:
                with arrived:
                    if not arrived.wait_for(lambda: frames, timeout=timeout_s):
                        raise RobotUnreachableError(
                            f"state: no frame from {self.robot!r} for {timeout_s:g} s"
                        )
                    payload = frames.popleft()
                received += 1
                yield decode_state(payload)
        finally:
            subscriber.undeclare()
