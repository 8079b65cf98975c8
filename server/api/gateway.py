"""The API's door to the controllers: Zenoh queries, robot discovery and the latest state.

Zenoh calls block, so every query runs in a worker thread and the event loop never waits on
the network. Queries are bounded by a timeout: an absent or stuck controller costs a request
at most `timeout_s`, then becomes a `ControllerUnreachableError` that the routes answer with 503.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import anyio
import anyio.to_thread
import numpy as np
import zenoh
from pydantic import ValidationError

from pds.clients.zenoh_session import open_session, query_first
from pds.protocol import keys
from pds.protocol.commands import ActiveTask, ControllerEvent, ControlReply
from pds.protocol.state_wire import (
    StateFrame,
    WireError,
    WrenchSigner,
    decode_state,
    encode_wrench,
)
from pds.protocol.transport import ZenohCredentials

Answer = TypeVar("Answer")

STATE_KEYS = f"{keys.PREFIX}/*/state/viz"
EVENT_KEYS = f"{keys.PREFIX}/*/events"
EVENTS_KEPT = 100
"""Latest events kept per robot (they are rare: switches, refusals, faults, sessions)."""
"""The decimated state frames of every robot (50 Hz each): enough for a REST snapshot."""

MAX_CONCURRENT_QUERIES = 32
"""Worker threads that may wait on controller queries at once. A separate pool from the one
that serves the database routes, so a stuck controller cannot starve them."""


class GatewayError(Exception):
    """A controller query without a usable answer; `str(err)` is the HTTP detail.

    Attributes:
        kind: A short label for metrics: "unreachable", "timeout", "invalid_reply",
            "unsupported_verb".
    """

    kind = "error"


class ControllerUnreachableError(GatewayError):
    """Nothing answers the robot's queryable, or nothing answered in time."""

    def __init__(self, detail: str, kind: str) -> None:
        super().__init__(detail)
        self.kind = kind


class InvalidReplyError(GatewayError):
    """A reply that is not a `ControlReply`, or a Zenoh error reply."""

    kind = "invalid_reply"


class UnsupportedVerbError(GatewayError):
    """A verb the protocol version of this install has no key expression for."""

    kind = "unsupported_verb"


@dataclass(frozen=True)
class ReceivedFrame:
    """A state frame and when the API received it (monotonic clock [s])."""

    frame: StateFrame
    received_s: float

    @property
    def age_s(self) -> float:
        """Seconds since it arrived: a stopped controller's last frame stays, and ages."""
        return time.monotonic() - self.received_s


class Gateway(Protocol):
    """What the routes need from the controllers (a fake in tests)."""

    async def query(
        self, robot: str, verb: str, body: dict[str, Any] | None = None
    ) -> ControlReply: ...

    async def robots(self) -> list[str]: ...

    async def active_task(self, robot: str) -> ActiveTask: ...

    def latest_frame(self, robot: str) -> ReceivedFrame | None: ...

    def events_after(self, robot: str, index: int) -> list[tuple[int, ControllerEvent]]: ...

    def put_wrench(self, robot: str, session: str, key: str, wrench: tuple[float, ...]) -> None: ...


class ZenohGateway:
    """A Zenoh peer of the API process.

    Args:
        connect: Endpoints to connect to (the controllers').
        timeout_s: Longest wait for a controller's reply [s].
        max_robots: Most robots whose latest frame is kept.
        credentials: Who the API is on Zenoh (the `operator` role); None: no authentication.
    """

    def __init__(
        self,
        connect: list[str],
        timeout_s: float,
        max_robots: int,
        credentials: ZenohCredentials | None = None,
    ) -> None:
        self._connect = connect
        self._credentials = credentials
        self._timeout_s = timeout_s
        self._max_robots = max_robots
        self._limiter = anyio.CapacityLimiter(MAX_CONCURRENT_QUERIES)
        self._frames: dict[str, ReceivedFrame] = {}
        self._frames_lock = threading.Lock()
        self._events: dict[str, deque[tuple[int, ControllerEvent]]] = {}
        self._event_count = 0
        self._session: zenoh.Session | None = None
        self._subscribers: list[zenoh.Subscriber[None]] = []

    def open(self) -> None:
        """Join the Zenoh network and start collecting state frames, events and liveliness.

        The API is a long-running service: it opens even when no controller is up yet (Zenoh
        keeps trying its endpoints), and answers 503 meanwhile."""
        session = self._session = open_session([], self._connect, self._credentials)
        self._subscribers = [
            session.declare_subscriber(STATE_KEYS, self._on_state),
            session.declare_subscriber(EVENT_KEYS, self._on_event),
            session.liveliness().declare_subscriber(keys.ALL_ALIVE, self._on_alive),
        ]

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []
        if self._session is not None:
            self._session.close()
            self._session = None

    async def query(
        self, robot: str, verb: str, body: dict[str, Any] | None = None
    ) -> ControlReply:
        """The controller's reply to `verb` with `body` (JSON); GatewayError without one."""
        try:
            key = keys.control(robot, verb)
        except ValueError as err:
            raise UnsupportedVerbError(str(err)) from err
        payload = None if body is None else json.dumps(body).encode()
        return await anyio.to_thread.run_sync(
            self._get_blocking,
            robot,
            verb,
            key,
            payload,
            ControlReply.model_validate_json,
            limiter=self._limiter,
        )

    async def robots(self) -> list[str]:
        """Ids of the robots whose controllers hold a liveliness token now."""
        return await anyio.to_thread.run_sync(self._robots_blocking, limiter=self._limiter)

    async def active_task(self, robot: str) -> ActiveTask:
        """The task the robot's controller runs now; GatewayError without an answer."""
        key = keys.active_task(robot)
        return await anyio.to_thread.run_sync(
            self._get_blocking,
            robot,
            "active_task",
            key,
            None,
            ActiveTask.model_validate_json,
            limiter=self._limiter,
        )

    def put_wrench(self, robot: str, session: str, key: str, wrench: tuple[float, ...]) -> None:
        """Put one wrench message on a perturbation session's key, signed with the session's
        key (non-blocking).

        The sequence is the wall clock in µs: increasing across messages and API restarts, as
        the controller requires, without keeping a counter per session.
        """
        message = encode_wrench(
            time.time_ns() // 1000, time.time(), wrench, WrenchSigner(key, robot, session)
        )
        self._open_session().put(keys.wrench(robot, session), message)

    def latest_frame(self, robot: str) -> ReceivedFrame | None:
        return self._frames.get(robot)

    def events_after(self, robot: str, index: int) -> list[tuple[int, ControllerEvent]]:
        """The robot's kept events numbered above `index` (numbers grow across robots)."""
        with self._frames_lock:
            return [item for item in self._events.get(robot, ()) if item[0] > index]

    def _get_blocking(
        self,
        robot: str,
        verb: str,
        key: str,
        payload: bytes | None,
        parse: Callable[[bytes], Answer],
    ) -> Answer:
        """The first reply to a query on `key` that `parse` accepts; GatewayError without one.

        The first valid reply ends the wait (`query_first`): peers that left, or that still
        owe an answer, cost nothing once one has come, and a peer that answers nonsense does not
        hide the controller's answer."""
        started = time.monotonic()
        answer, errors = query_first(
            self._open_session(), key, parse, payload=payload, timeout_s=self._timeout_s
        )
        if answer is not None:
            return answer
        waited = time.monotonic() - started
        # Zenoh ends a query at once when no queryable matches, and with an error reply when the
        # timeout expires: the time waited tells the two apart, whatever the error's text.
        if waited >= 0.9 * self._timeout_s:
            raise ControllerUnreachableError(
                f"controller {robot!r} unreachable (no reply within {self._timeout_s:g} s)",
                kind="timeout",
            )
        if errors:
            raise InvalidReplyError(
                f"controller {robot!r} answered {verb!r} with no valid reply: {errors[0]}"
            )
        raise ControllerUnreachableError(
            f"controller {robot!r} unreachable (nothing answers {key})", kind="unreachable"
        )

    def _robots_blocking(self) -> list[str]:
        found = set()
        liveliness = self._open_session().liveliness()
        for reply in liveliness.get(keys.ALL_ALIVE, timeout=self._timeout_s):
            if reply.ok is not None:
                robot = keys.robot_of(str(reply.ok.key_expr))
                if robot is not None:
                    found.add(robot)
        return sorted(found)

    def _open_session(self) -> zenoh.Session:
        if self._session is None:
            raise ControllerUnreachableError(
                "the API is not connected to Zenoh", kind="unreachable"
            )
        return self._session

    def _on_state(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: keep the newest valid frame per robot (cheap: 50 Hz per robot)."""
        robot = keys.robot_of(str(sample.key_expr))
        if robot is None:
            return
        try:
            frame = decode_state(sample.payload.to_bytes())
        except WireError:
            return  # not a frame of this protocol version: nothing to show
        if not _is_finite(frame):
            return  # JSON has no NaN; a controller faults before publishing one anyway
        with self._frames_lock:
            if robot in self._frames or len(self._frames) < self._max_robots:
                self._frames[robot] = ReceivedFrame(frame, time.monotonic())

    def _on_event(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: keep the robot's latest events; malformed ones are dropped."""
        robot = keys.robot_of(str(sample.key_expr))
        if robot is None:
            return
        try:
            event = ControllerEvent.model_validate_json(sample.payload.to_bytes())
        except ValidationError:
            return
        self._keep_event(robot, event)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: a controller's liveliness token came or went; the API says so among
        the robot's events (a controller that died cannot)."""
        robot = keys.robot_of(str(sample.key_expr))
        if robot is None:
            return
        received = self._frames.get(robot)
        if sample.kind == zenoh.SampleKind.PUT:
            kind, detail = "controller_up", "the controller is up (its liveliness token appeared)"
        else:
            kind, detail = (
                "controller_lost",
                "the controller is gone: stopped, crashed or unreachable (its liveliness token "
                "went away)",
            )
        time_s = 0.0 if received is None else received.frame.time_s
        self._keep_event(
            robot,
            ControllerEvent(type=kind, robot=robot, time_s=time_s, detail=detail, source="api"),
        )

    def _keep_event(self, robot: str, event: ControllerEvent) -> None:
        with self._frames_lock:
            if robot not in self._events and len(self._events) >= self._max_robots:
                return
            self._event_count += 1
            kept = self._events.setdefault(robot, deque(maxlen=EVENTS_KEPT))
            kept.append((self._event_count, event))


def _is_finite(frame: StateFrame) -> bool:
    arrays = (
        frame.q,
        frame.dq,
        frame.tau,
        frame.ee_position,
        frame.ee_quaternion_wxyz,
        frame.ee_twist,
        frame.external_wrench,
    )
    return all(bool(np.isfinite(a).all()) for a in arrays) and all(
        np.isfinite(v) for v in frame.energy.values()
    )
