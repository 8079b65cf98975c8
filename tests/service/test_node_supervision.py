"""The node's own safety nets, broken on purpose: a request handler that raises, a change worker
whose build raises, a control law that raises. Each becomes a refusal or a reported safe hold,
and the loop goes on ticking.

In-process (the node in a thread, a Zenoh peer on loopback), so that the failures can be
injected; the same node runs in `pds controller`.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from pds.protocol import keys
from pds.protocol.commands import ControlReply
from pds.protocol.state_wire import decode_state
from pds.protocol.task import load_task
from pds.protocol.transport import open_session
from pds.server.control.robot_model import RobotModel
from pds.server.service import controller_node
from pds.server.service.controller_node import ControllerNode
from pds.sim_backend.mujoco_backend import MujocoBackend
from tests.conftest import REPO_ROOT, free_port

ROBOT = "arm1"
TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"


class _Running:
    def __init__(self, node: ControllerNode, endpoint: str) -> None:
        self.node = node
        self.peer = open_session([], [endpoint], None, client=True)
        self.modes: list[str] = []
        self._subscriber = self.peer.declare_subscriber(
            keys.state_decimated(ROBOT),
            lambda sample: self.modes.append(decode_state(sample.payload.to_bytes()).mode),
        )

    def query(self, verb: str, body: Any = None) -> ControlReply:
        """The reply, with Zenoh's default consolidation: it comes only once the controller
        has let go of the query (a reference kept anywhere would cost the 10 s timeout)."""
        payload = None if body is None else json.dumps(body).encode()
        for reply in self.peer.get(keys.control(ROBOT, verb), payload=payload, timeout=10.0):
            assert reply.ok is not None, reply.err.payload.to_string() if reply.err else reply
            return ControlReply.model_validate_json(reply.ok.payload.to_bytes())
        raise AssertionError(f"no reply to {verb}")

    def ticking(self) -> bool:
        before = len(self.modes)
        time.sleep(0.3)
        return len(self.modes) > before + 5

    def close(self) -> None:
        self._subscriber.undeclare()
        self.peer.close()


@pytest.fixture
def running() -> Iterator[_Running]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session([endpoint], [], None)
    node = ControllerNode(ROBOT, load_task(TASK), session, MujocoBackend(), RobotModel())
    stop = threading.Event()
    loop = threading.Thread(target=node.run, args=(stop,), daemon=True)
    loop.start()
    running = _Running(node, endpoint)
    try:
        deadline = time.monotonic() + 10
        while not running.modes:
            assert time.monotonic() < deadline, "no state frame"
            time.sleep(0.02)
        yield running
    finally:
        stop.set()
        loop.join(timeout=10)
        running.close()
        node.close()
        session.close()


def test_a_request_handler_that_raises_is_a_refusal_and_the_loop_goes_on(
    running: _Running, monkeypatch: pytest.MonkeyPatch
) -> None:
    def boom(*_args: object) -> ControlReply:
        raise RuntimeError("injected")

    monkeypatch.setattr(running.node, "_handle_session", boom)
    reply = running.query("session", {"action": "open"})
    assert not reply.ok and reply.detail == (
        "session: internal error (RuntimeError); nothing was changed"
    )
    monkeypatch.undo()
    status = running.query("status").status
    assert status is not None and status.rejects == {"internal_error": 1}
    assert status.mode == "running" and status.sessions == []
    assert running.ticking()
    assert running.query("session", {"action": "open"}).ok  # the handler works again


def test_a_change_that_fails_to_build_is_refused_and_the_worker_goes_on(
    running: _Running, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Finding 2: a payload that killed the change worker left every later task, gains or
    resume request unanswered until a restart."""
    task = {"task": load_task(TASK).model_dump(mode="json")}
    real = controller_node.build_controller

    def failing(*args: object, **kwargs: object) -> object:
        raise MemoryError("injected")

    monkeypatch.setattr(controller_node, "build_controller", failing)
    refused = running.query("task", task)
    assert not refused.ok
    assert refused.detail == "task: could not be built (internal error: MemoryError)"
    # The 2 KB nesting bomb that killed the worker, now refused with its reason.
    bomb = running.peer.get(keys.control(ROBOT, "task"), payload=b"[" * 1000, timeout=10.0)
    (answer,) = [ControlReply.model_validate_json(r.ok.payload.to_bytes()) for r in bomb]
    assert not answer.ok and "nested deeper than 32 levels" in (answer.detail or "")
    monkeypatch.setattr(controller_node, "build_controller", real)
    switched = running.query("task", task)
    assert switched.ok, switched.detail  # the worker is alive
    status = running.query("status").status
    assert status is not None and status.rejects == {"internal_error": 1, "too_deep": 1}


def test_a_control_law_that_raises_puts_the_robot_in_a_reported_safe_hold(
    running: _Running, monkeypatch: pytest.MonkeyPatch
) -> None:
    controller = running.node._controller

    def broken(*_args: object) -> object:
        raise FloatingPointError("injected")

    monkeypatch.setattr(controller, "compute", broken)
    deadline = time.monotonic() + 5
    while "fault" not in running.modes:
        assert time.monotonic() < deadline, "no fault"
        time.sleep(0.02)
    status = running.query("status").status
    assert status is not None and status.mode == "fault"
    assert status.fault == "controller error: FloatingPointError: injected"
    assert running.ticking() and running.modes[-1] == "fault"  # holding, still publishing
    refused = running.query("session", {"action": "open"})
    assert not refused.ok and "fault" in (refused.detail or "")
