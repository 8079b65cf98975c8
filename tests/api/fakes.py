"""Test doubles and sample data of the API tests."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pds.protocol.commands import (
    ActiveTask,
    ControllerEvent,
    ControllerStatus,
    ControlReply,
    SessionLimits,
    SessionStatus,
)
from pds.protocol.state_wire import ENERGY_FIELDS, StateFrame
from pds.protocol.task import TaskSpec, parse_task
from pds.server.api.gateway import ControllerUnreachableError, ReceivedFrame

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

TASK = {
    "name": "reach",
    "ds": {
        "type": "linear",
        "A": [[-1.5, 0.0, 0.0], [0.0, -1.5, 0.0], [0.0, 0.0, -1.5]],
        "attractor": [0.55, 0.0, 0.35],
    },
    "start": {"position_m": [0.55, 0.25, 0.55]},
}


def controller_status(robot: str, sessions: list[SessionStatus] | None = None) -> ControllerStatus:
    return ControllerStatus(
        robot=robot,
        mode="running",
        task="reach",
        sequence=1000,
        time_s=1.0,
        tank_J=9.5,
        max_passivity_residual_J=1e-9,
        passivity_tolerance_J=1e-6,
        rejected_wrenches=0,
        rejected_commands=0,
        deadline_misses=0,
        sessions=sessions or [],
    )


def state_frame(sequence: int = 42) -> StateFrame:
    seven = np.linspace(0.1, 0.7, 7)
    return StateFrame(
        sequence=sequence,
        time_s=sequence * 1e-3,
        mode="running",
        rejected_wrenches=0,
        q=seven,
        dq=np.zeros(7),
        tau=-seven,
        ee_position=np.array([0.55, 0.0, 0.35]),
        ee_quaternion_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
        ee_twist=np.zeros(6),
        external_wrench=np.zeros(6),
        energy={name: float(i) for i, name in enumerate(ENERGY_FIELDS)},
    )


class FakeGateway:
    """Answers every query like a willing controller, and records what it was asked.

    `refuse[verb] = detail` makes that verb answer ok=false with the detail.
    """

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, dict[str, Any] | None]] = []
        self.refuse: dict[str, str] = {}
        self.frames: dict[str, ReceivedFrame] = {}
        self.alive = ["arm1"]
        self.tasks: dict[str, TaskSpec] = {}
        self.absent: set[str] = set()
        self.sessions: dict[str, SessionStatus] = {}
        self.events: dict[str, list[tuple[int, ControllerEvent]]] = {}
        self.wrenches: list[tuple[str, str, tuple[float, ...]]] = []

    async def query(
        self, robot: str, verb: str, body: dict[str, Any] | None = None
    ) -> ControlReply:
        self.calls.append((robot, verb, body))
        if verb in self.refuse:
            return ControlReply(ok=False, detail=self.refuse[verb], status=controller_status(robot))
        if verb == "session" and body is not None and body.get("action") == "open":
            limits = SessionLimits.model_validate(body["limits"])
            self.sessions[body["session"]] = SessionStatus(
                session=body["session"],
                limits=limits,
                messages=0,
                rejected=0,
                work_J=0.0,
                force_N=[0.0, 0.0, 0.0],
                state="active",
                expires_in_s=limits.ttl_s - 0.001,
            )
        closing = verb == "session" and body is not None and body.get("action") == "close"
        if closing and body is not None and self.sessions.pop(body["session"], None) is None:
            detail = f"session: no open session {body['session']!r}"
            return ControlReply(ok=False, detail=detail, status=controller_status(robot))
        return ControlReply(ok=True, status=controller_status(robot, list(self.sessions.values())))

    async def robots(self) -> list[str]:
        return list(self.alive)

    async def active_task(self, robot: str) -> ActiveTask:
        """`tasks[robot]`, TASK by default; `absent` robots are unreachable."""
        if robot in self.absent:
            raise ControllerUnreachableError(f"controller {robot!r} unreachable", "unreachable")
        return ActiveTask(robot=robot, task=self.tasks.get(robot) or parse_task(TASK))

    def latest_frame(self, robot: str) -> ReceivedFrame | None:
        return self.frames.get(robot)

    def events_after(self, robot: str, index: int) -> list[tuple[int, ControllerEvent]]:
        return [item for item in self.events.get(robot, []) if item[0] > index]

    def put_wrench(self, robot: str, session: str, wrench: tuple[float, ...]) -> None:
        self.wrenches.append((robot, session, wrench))


def received(frame: StateFrame) -> ReceivedFrame:
    return ReceivedFrame(frame, time.monotonic())
