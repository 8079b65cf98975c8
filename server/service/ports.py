"""The controller node's Zenoh ports: what it declares, and the inboxes its callbacks fill.

Zenoh's threads run the callbacks; they only append to bounded deques (what does not fit is
dropped and counted) or answer from immutable objects the tick swaps in whole (the status
snapshot, the active task's reply). The tick drains the inboxes at its start.
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from collections.abc import Callable

import zenoh

from pds.protocol import keys
from pds.protocol.state_wire import WRENCH_SIZE
from pds.server.service.status import StatusSnapshot, send_reply, status_reply
from pds.server.service.wrench_sessions import TELEOP_MESSAGE_SIZES

WRENCH_SIZES = frozenset((WRENCH_SIZE,))

CONTROL_INBOX = 256
"""Control requests waiting for the loop; more are dropped (the querier gets no reply)."""
WRENCH_INBOX = 1024
"""Wrench messages waiting for the loop; more are dropped."""
_EMPTY_BODIES = (b"", b"{}")


class ControllerPorts:
    """The Zenoh entities of one robot's controller.

    Args:
        robot_id: The robot's name in the key expressions.
        session: An open Zenoh session (the ports declare their entities on it; it remains the
            caller's).
        active_task_reply: The active task's reply, until `active_task_reply` is set again.
    """

    def __init__(self, robot_id: str, session: zenoh.Session, active_task_reply: bytes) -> None:
        self.active_task_reply = active_task_reply
        """Replaced whole by the tick on a switch (the reply's JSON is made off the tick)."""
        self.snapshot: StatusSnapshot | None = None
        """The latest status snapshot; replaced whole by the tick."""
        # deque.append and popleft are atomic; the lock only guards the drop counters and the
        # length checks.
        self.wrench_inbox: deque[tuple[str, bytes | None, int]] = deque()
        self.control_inbox: deque[tuple[str, zenoh.Query]] = deque()
        self._lock = threading.Lock()
        self._dropped: Counter[str] = Counter()

        self.state = session.declare_publisher(
            keys.state(robot_id),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self.state_decimated = session.declare_publisher(
            keys.state_decimated(robot_id), congestion_control=zenoh.CongestionControl.DROP
        )
        # Events are rare and matter: a queue of their own, apart from the state frames.
        self.events = session.declare_publisher(
            keys.events(robot_id), priority=zenoh.Priority.INTERACTIVE_HIGH
        )
        self._session = session
        self._wrench_sub = session.declare_subscriber(keys.wrench_all(robot_id), self._on_wrench)
        self._teleop_sub = session.declare_subscriber(
            keys.teleop_master_all(robot_id), self._on_teleop
        )
        self._queryables = [
            session.declare_queryable(
                keys.session_control_all(robot_id)
                if verb == "session"
                else keys.control(robot_id, verb),
                self._handler(verb),
            )
            for verb in keys.CONTROL_VERBS
        ]
        self._queryables.append(
            session.declare_queryable(keys.active_task(robot_id), self._on_active_task)
        )
        self._alive = session.liveliness().declare_token(keys.alive(robot_id))

    def take_dropped(self) -> Counter[str]:
        """The messages dropped since the last call, by inbox ("wrench", "control")."""
        with self._lock:
            dropped, self._dropped = self._dropped, Counter()
        return dropped

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        self._alive.undeclare()
        for queryable in self._queryables:
            queryable.undeclare()
        self._wrench_sub.undeclare()
        self._teleop_sub.undeclare()
        for publisher in (self.state, self.state_decimated, self.events):
            publisher.undeclare()

    # -- Zenoh callbacks ----------------------------------------------------------------------

    def _on_wrench(self, sample: zenoh.Sample) -> None:
        self._enqueue(sample, WRENCH_SIZES)

    def _on_teleop(self, sample: zenoh.Sample) -> None:
        self._enqueue(sample, TELEOP_MESSAGE_SIZES)

    def _enqueue(self, sample: zenoh.Sample, sizes: frozenset[int]) -> None:
        payload = sample.payload
        size = len(payload)
        with self._lock:
            if len(self.wrench_inbox) >= WRENCH_INBOX:
                self._dropped["wrench"] += 1
                return
        # A message of the wrong size is rejected for its size: not worth copying.
        self.wrench_inbox.append(
            (str(sample.key_expr), payload.to_bytes() if size in sizes else None, size)
        )

    def put_teleop(self, key: str, packet: bytes) -> None:
        """Send a teleoperation session's packet back to its master (from the tick: a
        non-blocking put, dropped if the link is congested)."""
        self._session.put(
            key,
            packet,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )

    def _on_active_task(self, query: zenoh.Query) -> None:
        # Read-only and prebuilt: the reply is an immutable bytes object the tick swaps whole.
        send_reply(query, self.active_task_reply)

    def _handler(self, verb: str) -> Callable[[zenoh.Query], None]:
        def enqueue(query: zenoh.Query) -> None:
            if verb == "status" and self._plain(query):
                # Answered here, from the latest snapshot: the tick makes no JSON for it.
                send_reply(query, status_reply(self.snapshot))
                return
            with self._lock:
                if len(self.control_inbox) >= CONTROL_INBOX:
                    self._dropped["control"] += 1
                    return  # Zenoh ends the query without a reply once it is dropped
            self.control_inbox.append((verb, query))

        return enqueue

    @staticmethod
    def _plain(query: zenoh.Query) -> bool:
        """An empty body (or `{}`): anything else goes to the tick, which validates, counts
        and answers it."""
        payload = query.payload
        return payload is None or (len(payload) <= 2 and payload.to_bytes() in _EMPTY_BODIES)
