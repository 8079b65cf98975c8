"""The node's status snapshot and its outbox: what leaves the tick without costing it.

The tick copies its figures into an immutable `StatusSnapshot` every `SNAPSHOT_TICKS` ticks
(and on a tick that handled a request, so that a reply is never older than what it answers)
and swaps it in whole. A status query is answered from the latest snapshot by the Zenoh thread
that receives it. Replies to the other requests and events go to the `Outbox`, a thread that
builds their JSON and sends them: no JSON is made in the tick.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from pds.protocol.commands import (
    ControllerStatus,
    ControlReply,
    InteractionStatus,
    RobotBackendStatus,
    SealedSessionGrant,
    SessionEntry,
    SessionGrant,
    SessionStatus,
    as_json,
)
from pds.protocol.sealing import SealError
from pds.server.control.control_loop import Mode

_LOG = logging.getLogger(__name__)

SNAPSHOT_TICKS = 10
"""Every how many ticks the status snapshot is renewed (10 ms at 1 kHz)."""
OUTBOX_SIZE = 4096
"""Replies and events waiting to be sent; more are dropped and counted."""


@dataclass(frozen=True)
class StatusSnapshot:
    """The controller's status at one tick, as plain values (see `ControllerStatus`)."""

    robot: str
    mode: Mode
    task: str
    sequence: int
    time_s: float
    tank_J: float
    max_passivity_residual_J: float
    max_residual_drawup_J: float
    passivity_tolerance_J: float
    passive: bool
    verdict_reasons: tuple[str, ...]
    rejected_wrenches: int
    rejected_commands: int
    rejects: dict[str, int]
    deadline_misses: int
    sessions: tuple[SessionStatus, ...]
    interaction: InteractionStatus
    pending_change: str | None
    fault: str | None
    hold_reason: str | None
    backend_kind: str
    backend_model: str
    backend_simulated: bool
    backend_problem: str | None
    backend_link: dict[str, int]
    note: str | None

    def status(self) -> ControllerStatus:
        """As the protocol's message (made off the tick)."""
        return ControllerStatus(
            robot=self.robot,
            mode=self.mode,
            task=self.task,
            sequence=self.sequence,
            time_s=self.time_s,
            tank_J=self.tank_J,
            max_passivity_residual_J=self.max_passivity_residual_J,
            max_residual_drawup_J=self.max_residual_drawup_J,
            passivity_tolerance_J=self.passivity_tolerance_J,
            passive=self.passive,
            verdict_reasons=list(self.verdict_reasons),
            rejected_wrenches=self.rejected_wrenches,
            rejected_commands=self.rejected_commands,
            rejects=dict(self.rejects),
            deadline_misses=self.deadline_misses,
            sessions=list(self.sessions),
            interaction=self.interaction,
            pending_change=self.pending_change,
            fault=self.fault,
            hold_reason=self.hold_reason,
            backend=RobotBackendStatus(
                kind=self.backend_kind,
                model=self.backend_model,
                simulated=self.backend_simulated,
                problem=self.backend_problem,
                link=self.backend_link,
            ),
            note=self.note,
        )


@dataclass(frozen=True)
class Reply:
    """A reply the outbox is to send: `ok`, `detail`, the status at the tick that made it."""

    query: zenoh.Query
    ok: bool
    detail: str | None
    snapshot: StatusSnapshot
    grant: SessionGrant | None = None
    seal_to: str | None = None
    """The opener's public key, which the grant's key is sealed to here, off the tick (an
    X25519 exchange costs a few hundred µs)."""
    session: SessionStatus | None = None
    sessions: tuple[SessionEntry, ...] | None = None

    def payload(self) -> bytes:
        sealed = None
        ok, detail = self.ok, self.detail
        if self.grant is not None and self.seal_to is not None:
            try:
                sealed = SealedSessionGrant.seal(self.grant, self.seal_to, self.snapshot.robot)
            except SealError as err:  # seal_to was checked before the open: not expected
                ok, detail = False, f"session: the key could not be sealed ({err})"
        return as_json(
            ControlReply(
                ok=ok,
                detail=detail,
                status=self.snapshot.status(),
                grant=sealed,
                session=self.session,
                sessions=None if self.sessions is None else list(self.sessions),
            )
        )


@dataclass(frozen=True)
class Event:
    """An event the outbox is to publish."""

    kind: str
    robot: str
    time_s: float
    detail: str

    def payload(self) -> bytes:
        return json.dumps(
            {"type": self.kind, "robot": self.robot, "time_s": self.time_s, "detail": self.detail}
        ).encode()


@dataclass
class Outbox:
    """A thread that sends the tick's replies and events, in the order they were made.

    Args:
        publish_event: Puts an event's payload on the events key.
    """

    publish_event: Callable[[bytes], None]
    dropped: int = 0
    _queue: queue.Queue[Reply | Event | None] = field(
        default_factory=lambda: queue.Queue(OUTBOX_SIZE)
    )
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="outbox", daemon=True)
        self._thread.start()

    def put(self, item: Reply | Event) -> None:
        """Queue `item` (from the tick: never blocks; a full outbox drops and counts it)."""
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def close(self, timeout_s: float = 5.0) -> None:
        """Send what is queued, then stop the thread."""
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(timeout_s)
        self._thread = None

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            try:
                if isinstance(item, Event):
                    self.publish_event(item.payload())
                else:
                    send_reply(item.query, item.payload())
            except Exception:  # a bad item must not stop the replies behind it
                _LOG.exception("outbox: could not send a %s", type(item).__name__)
            # A query is answered for good only once every reference to it is gone.
            del item


def send_reply(query: zenoh.Query, payload: bytes) -> None:
    """Answer `query`; a querier that is gone has nobody to answer."""
    try:
        query.reply(query.key_expr, payload)
    except zenoh.ZError as err:
        _LOG.debug("reply not sent: %s", err)


def status_reply(snapshot: StatusSnapshot | None) -> bytes:
    """The reply to a status query, from `snapshot` (made by the Zenoh thread asking)."""
    if snapshot is None:
        return as_json(ControlReply(ok=False, detail="status: the controller is starting"))
    return as_json(ControlReply(ok=True, status=snapshot.status()))
