"""What a robot does now: its active task, and a live state stream over WebSocket.

The stream is for dashboards: at `STREAM_HZ` it sends the newest state frame the API holds (the
controller's 50 Hz stream), as `StateFrame.as_dict` makes it: the robot's state, the energy
audit's terms and verdict, and the tracking figures the controller computed with the task's DS,
f(x), the attractor, the distance to it and ‖ẋ − f(x)‖. The API builds no DS (it never loads
the control core). It asks the controller for its active task (for the task's name) only when
the frame's task revision changes, or the controller came back.
"""

from __future__ import annotations

import math
import time
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

from pds.clients.fleet import EVENTS_KEPT, LinkError, ReceivedFrame
from pds.protocol import keys
from pds.protocol.commands import ActiveTask, ControllerEvent
from pds.server.api.deps import (
    CONTROLLER_ERRORS,
    AllowedOrigin,
    ControllerDep,
    GatewayDep,
    RobotIdDep,
)
from pds.server.api.gateway import Gateway
from pds.server.api.schemas import EventsPublic

router = APIRouter(prefix="/v1/robots", tags=["live"])

STREAM_HZ = 25.0
"""Messages per second on a stream: smooth plots, and 1/2 of the frames the API receives."""
TASK_RETRY_S = 1.0
"""After a failed active-task query, the stream asks again no sooner than this [s]."""
STALE_AFTER_S = 0.5
"""A frame older than this means the controller stopped publishing (10 missed 50 Hz frames)."""


@router.get("/{robot}/events")
async def read_events(
    robot: RobotIdDep,
    gateway: GatewayDep,
    limit: Annotated[int, Query(ge=1, le=EVENTS_KEPT)] = 20,
) -> EventsPublic:
    """The robot's latest events, newest last: the controller's (task switches, refused
    changes, holds, faults, sessions), as the API received them on `pds/<robot>/events`, and the
    API's own (`controller_lost`, `controller_up`, from the controller's liveliness)."""
    events = [event for _index, event in gateway.events_after(robot, 0)][-limit:]
    return EventsPublic(robot=robot, data=events, count=len(events))


@router.get("/{robot}/task", responses=CONTROLLER_ERRORS)
async def read_active_task(controller: ControllerDep) -> ActiveTask:
    """The task the controller runs now, with its current gains (the DS in full)."""
    return await controller.active_task()


def stream_message(robot: str, received: ReceivedFrame, task: str | None) -> dict[str, Any]:
    """One stream message: the frame (`StateFrame.as_dict`), its age and the task's name."""
    message = {
        "type": "state",
        "robot": robot,
        "age_s": round(received.age_s, 4),
        "task": task,
        **received.frame.as_dict(),
    }
    # JSON has no NaN or infinity: the gateway drops non-finite frames, but a dashboard must
    # never receive an unparsable message.
    return _finite(message)


class _TaskName:
    """The active task's name, fetched again only when the frame's task revision changes (or
    the controller came back: a new process counts revisions from 0 again)."""

    def __init__(self) -> None:
        self.name: str | None = None
        self._revision: int | None = None
        self._failed_s = -math.inf

    def forget(self) -> None:
        self._revision = None

    async def refresh(self, gateway: Gateway, robot: str, revision: int) -> None:
        if revision == self._revision or time.monotonic() - self._failed_s < TASK_RETRY_S:
            return
        try:
            active = await gateway.active_task(robot)
        except LinkError:
            self._failed_s = time.monotonic()
            return  # keep the last name; asked again after TASK_RETRY_S
        self.name, self._revision = active.task.name, revision


def _event_message(event: ControllerEvent) -> dict[str, Any]:
    """A controller event on the stream: `type` "event", the event's own kind in `event`."""
    return {
        "type": "event",
        "event": event.type,
        "robot": event.robot,
        "time_s": event.time_s,
        "detail": event.detail,
        "source": event.source,
    }


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_finite(item) for item in value]
    return value


@router.websocket("/{robot}/stream", dependencies=[AllowedOrigin])
async def stream_state(websocket: WebSocket, robot: str, gateway: GatewayDep) -> None:
    """Live state of one robot as JSON messages (`type`: "state", "waiting", "stale", or
    "event" for a controller event, with its own kind in `event`)."""
    if not keys.ROBOT_ID_PATTERN.fullmatch(robot):
        await websocket.close(code=1008, reason="robot id: 1-64 characters from A-Z a-z 0-9 _ -")
        return
    await websocket.accept()
    task = _TaskName()
    last_sequence = -1
    # Events from now on (the REST route gives the ones before).
    events = gateway.events_after(robot, 0)
    last_event = events[-1][0] if events else 0
    period_s = 1.0 / STREAM_HZ
    try:
        while True:
            started = time.monotonic()
            for index, event in gateway.events_after(robot, last_event):
                last_event = index
                if event.type in ("controller_up", "controller_lost"):
                    task.forget()
                await websocket.send_json(_event_message(event))
            received = gateway.latest_frame(robot)
            if received is None:
                detail = gateway.wire_error(robot) or "no state frame received yet"
                await websocket.send_json({"type": "waiting", "robot": robot, "detail": detail})
            elif received.age_s > STALE_AFTER_S:
                await websocket.send_json(
                    {
                        "type": "stale",
                        "robot": robot,
                        "age_s": round(received.age_s, 2),
                        "detail": f"no state frame for {received.age_s:.1f} s",
                    }
                )
            elif received.frame.sequence != last_sequence:
                last_sequence = received.frame.sequence
                await task.refresh(gateway, robot, received.frame.task_revision)
                await websocket.send_json(stream_message(robot, received, task.name))
            await anyio.sleep(max(0.0, period_s - (time.monotonic() - started)))
    except WebSocketDisconnect:
        return
