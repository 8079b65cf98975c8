"""What a robot does now: its active task, and a live state stream over WebSocket.

The stream is for dashboards: at `STREAM_HZ` it sends the newest state frame the API holds (the
controller's 50 Hz stream) with what a plot needs derived from it: the force norm, the energy
audit's terms, and the tracking figures against the active task's DS, distance to the attractor
and ‖ẋ − f(x)‖. It never queries the controller per frame: the active task is refreshed once per
`TASK_REFRESH_S`, and the DS is built from it outside the event loop.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Annotated, Any

import anyio
import anyio.to_thread
import numpy as np
from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

from pds.protocol import keys
from pds.protocol.commands import ActiveTask, ControllerEvent
from pds.protocol.task import TaskSpec
from pds.server.api.deps import (
    CONTROLLER_ERRORS,
    AllowedOrigin,
    ControllerDep,
    GatewayDep,
    RobotIdDep,
)
from pds.server.api.gateway import EVENTS_KEPT, GatewayError, ReceivedFrame
from pds.server.api.schemas import EventsPublic
from pds.server.control.dynamical_system import DynamicalSystem
from pds.server.control.factory import build_task_ds

router = APIRouter(prefix="/v1/robots", tags=["live"])

STREAM_HZ = 25.0
"""Messages per second on a stream: smooth plots, and 1/2 of the frames the API receives."""
TASK_REFRESH_S = 1.0
"""How often a stream asks the controller for its active task (switches show within this)."""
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


@dataclass(frozen=True)
class _TaskView:
    """The active task as the stream uses it."""

    spec: TaskSpec
    ds: DynamicalSystem | None
    """None for a DS the API cannot build (then no tracking figures)."""


def _view(active: ActiveTask) -> _TaskView:
    try:
        ds: DynamicalSystem | None = build_task_ds(active.task)
    except (ValueError, TypeError):
        ds = None
    return _TaskView(active.task, ds)


def stream_message(robot: str, received: ReceivedFrame, task: _TaskView | None) -> dict[str, Any]:
    """One stream message: the frame's figures, and tracking against `task`'s DS."""
    frame = received.frame
    position = frame.ee_position
    velocity = frame.ee_twist[:3]
    force = frame.external_wrench[:3]
    message: dict[str, Any] = {
        "type": "state",
        "robot": robot,
        "sequence": frame.sequence,
        "time_s": frame.time_s,
        "age_s": round(received.age_s, 4),
        "mode": frame.mode,
        "rejected_wrenches": frame.rejected_wrenches,
        "q": frame.q.tolist(),
        "ee_position": position.tolist(),
        "ee_velocity": velocity.tolist(),
        "external_force": force.tolist(),
        "external_force_N": float(np.linalg.norm(force)),
        "energy": {f"{name}_J": value for name, value in frame.energy.items()},
        "task": None,
        "attractor": None,
        "distance_to_attractor_m": None,
        "velocity_error_m_s": None,
    }
    if task is not None:
        message["task"] = task.spec.name
        if task.ds is not None and task.ds.dim == 3:
            attractor = task.ds.attractor
            desired = task.ds.velocity(position)
            message |= {
                "attractor": attractor.tolist(),
                "distance_to_attractor_m": float(np.linalg.norm(position - attractor)),
                "velocity_error_m_s": float(np.linalg.norm(velocity - desired)),
            }
    # JSON has no NaN or infinity: the gateway drops non-finite frames, and a DS never yields one
    # at a finite point, but a dashboard must never receive an unparsable message.
    return _finite(message)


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
    task: _TaskView | None = None
    task_checked_s = -math.inf
    last_sequence = -1
    # Events from now on (the REST route gives the ones before).
    events = gateway.events_after(robot, 0)
    last_event = events[-1][0] if events else 0
    period_s = 1.0 / STREAM_HZ
    try:
        while True:
            started = time.monotonic()
            if started - task_checked_s >= TASK_REFRESH_S:
                task_checked_s = started
                try:
                    active = await gateway.active_task(robot)
                    if task is None or active.task != task.spec:
                        task = await anyio.to_thread.run_sync(_view, active)
                except GatewayError:
                    pass  # keep the last view; the frames say whether the robot is there
            for index, event in gateway.events_after(robot, last_event):
                last_event = index
                await websocket.send_json(_event_message(event))
            received = gateway.latest_frame(robot)
            if received is None:
                await websocket.send_json(
                    {"type": "waiting", "robot": robot, "detail": "no state frame received yet"}
                )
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
                await websocket.send_json(stream_message(robot, received, task))
            await anyio.sleep(max(0.0, period_s - (time.monotonic() - started)))
    except WebSocketDisconnect:
        return
