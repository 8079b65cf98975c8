"""The API's door to the controllers: the fleet client (`pds.clients.fleet`) behind async calls.

Zenoh calls block, so every query runs in a worker thread and the event loop never waits on
the network. Queries are bounded by a timeout: an absent or stuck controller costs a request
at most `timeout_s`, then becomes one of the fleet's `LinkError`s, which `deps` turns into HTTP
errors. The fleet keeps every robot's newest frame of its 50 Hz stream, its events and its
liveliness; the gateway adds the API's own events, `controller_up` and `controller_lost`, from
the liveliness (a controller that died cannot say so).
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import anyio
import anyio.to_thread

from pds.clients.fleet import EVENTS_KEPT, Fleet, ReceivedFrame, RobotUnreachableError
from pds.clients.relay import RelayUnreachableError, ask_relay
from pds.clients.teleop import TeleopChannel
from pds.clients.zenoh_session import open_session
from pds.protocol import keys
from pds.protocol.commands import ActiveTask, ControllerEvent, ControlReply, SessionGrant
from pds.protocol.relay_wire import NetworkUpdate, RelayReply
from pds.protocol.state_wire import WrenchSigner, encode_wrench
from pds.protocol.transport import ZenohCredentials

__all__ = ["EVENTS_KEPT", "Gateway", "ReceivedFrame", "ZenohGateway"]

MAX_CONCURRENT_QUERIES = 32
"""Worker threads that may wait on controller queries at once. A separate pool from the one
that serves the database routes, so a stuck controller cannot starve them."""


class Gateway(Protocol):
    """What the routes need from the controllers (a fake in tests). Failed queries raise the
    fleet's `LinkError`s, a refusal `ControllerRefusedError`."""

    async def query(
        self, robot: str, verb: str, body: dict[str, Any] | None = None
    ) -> ControlReply: ...

    async def robots(self) -> list[str]: ...

    async def active_task(self, robot: str) -> ActiveTask: ...

    def latest_frame(self, robot: str) -> ReceivedFrame | None: ...

    def wire_error(self, robot: str) -> str | None: ...

    def events_after(self, robot: str, index: int) -> list[tuple[int, ControllerEvent]]: ...

    def put_wrench(self, robot: str, session: str, key: str, wrench: tuple[float, ...]) -> None: ...

    def teleop_channel(self, robot: str, grant: SessionGrant) -> TeleopChannel: ...

    async def relay(self, update: NetworkUpdate | None = None) -> RelayReply:
        """The relay's status (`update` None) or its answer to `update`;
        `RelayUnreachableError` when no relay answers."""
        ...


class ZenohGateway:
    """A Zenoh peer of the API process.

    Args:
        connect: Endpoints to connect to (the controllers').
        timeout_s: Longest wait for a controller's reply [s].
        max_robots: Most robots whose latest frame and events are kept.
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
        self._fleet: Fleet | None = None

    def open(self) -> None:
        """Join the Zenoh network and start collecting state frames, events and liveliness.

        The API is a long-running service: it opens even when no controller is up yet (Zenoh
        keeps trying its endpoints), and answers 503 meanwhile."""
        session = open_session([], self._connect, self._credentials)
        self._fleet = Fleet(
            session,
            timeout_s=self._timeout_s,
            max_robots=self._max_robots,
            on_liveliness=self._on_liveliness,
            owns_session=True,
        )

    def close(self) -> None:
        if self._fleet is not None:
            self._fleet.close()
            self._fleet = None

    async def query(
        self, robot: str, verb: str, body: dict[str, Any] | None = None
    ) -> ControlReply:
        """The controller's accepted reply to `verb` with `body` (JSON)."""
        fleet = self._connected()
        return await anyio.to_thread.run_sync(
            fleet.request, robot, verb, body, limiter=self._limiter
        )

    async def robots(self) -> list[str]:
        """Ids of the robots whose controllers hold a liveliness token now."""
        return sorted(self._connected().alive())

    async def active_task(self, robot: str) -> ActiveTask:
        """The task the robot's controller runs now."""
        fleet = self._connected()
        return await anyio.to_thread.run_sync(fleet.active_task, robot, limiter=self._limiter)

    def put_wrench(self, robot: str, session: str, key: str, wrench: tuple[float, ...]) -> None:
        """Put one wrench message on a perturbation session's key, signed with the session's
        key (non-blocking).

        The sequence is the wall clock in µs: increasing across messages and API restarts, as
        the controller requires, without keeping a counter per session.
        """
        message = encode_wrench(
            time.time_ns() // 1000, time.time(), wrench, WrenchSigner(key, robot, session)
        )
        self._connected().session.put(keys.wrench(robot, session), message)

    def teleop_channel(self, robot: str, grant: SessionGrant) -> TeleopChannel:
        """The master's side of a teleoperation session on the API's Zenoh session (the
        browser master); close it when done."""
        return TeleopChannel(self._connected().session, robot, grant)

    async def relay(self, update: NetworkUpdate | None = None) -> RelayReply:
        """Ask the `pds relay` the API is connected through (docs/network.md)."""
        if self._fleet is None:
            raise RelayUnreachableError("the API is not connected to Zenoh")
        session = self._fleet.session
        return await anyio.to_thread.run_sync(ask_relay, session, update, limiter=self._limiter)

    def latest_frame(self, robot: str) -> ReceivedFrame | None:
        return None if self._fleet is None else self._fleet.latest(robot)

    def wire_error(self, robot: str) -> str | None:
        return None if self._fleet is None else self._fleet.wire_error(robot)

    def events_after(self, robot: str, index: int) -> list[tuple[int, ControllerEvent]]:
        """The robot's kept events numbered above `index` (numbers grow across robots)."""
        return [] if self._fleet is None else self._fleet.events_after(robot, index)

    def _connected(self) -> Fleet:
        if self._fleet is None:
            raise RobotUnreachableError("the API is not connected to Zenoh")
        return self._fleet

    def _on_liveliness(self, robot: str, alive: bool) -> None:
        """Zenoh's thread: a controller's liveliness token came or went."""
        fleet = self._fleet
        if fleet is None:
            return
        if alive:
            kind, detail = "controller_up", "the controller is up (its liveliness token appeared)"
        else:
            kind, detail = (
                "controller_lost",
                "the controller is gone: stopped, crashed or unreachable (its liveliness token "
                "went away)",
            )
        received = fleet.latest(robot)
        time_s = 0.0 if received is None else received.frame.time_s
        fleet.record_event(
            robot,
            ControllerEvent(type=kind, robot=robot, time_s=time_s, detail=detail, source="api"),
        )
