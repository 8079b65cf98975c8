"""Teach mode: the API records a robot's end effector as a demonstration stroke while a person
moves the arm (the dashboard's teleoperation pad, a push, a hand on a real arm), from the state
frames it receives anyway (50 Hz, the controller's decimated stream). Nothing of this runs in
the controller: its tick does not know it is being recorded.

One recording per robot at a time. `serve` (the app's lifespan) takes the frames that came since
its last look, every `POLL_S`; the gateway keeps the last `RECENT_FRAMES` (0.3 s at 50 Hz), so a
poll late by less than that loses nothing. A restarted controller (its frames count from 0
again) ends the stroke: the recording keeps what it has and says so (`ended`). A stroke is at
most `MAX_SAMPLES_PER_STROKE` samples; beyond that it stops growing (`full`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import anyio

from pds.protocol.learning import MAX_SAMPLES_PER_STROKE
from pds.server.api.gateway import Gateway

__all__ = ["POLL_S", "Recording", "RecordingError", "Recordings"]

POLL_S = 0.1


class RecordingError(RuntimeError):
    """A recording that cannot start (one runs) or stop (none runs): `str(err)` says which."""


@dataclass
class Recording:
    """One robot's recording.

    Attributes:
        gateway: Where its frames come from.
        robot: Whose end effector.
        set_id: The stored set the stroke joins, or None for a new set called `name`.
        name: The new set's name (None with `set_id`).
        started_at: When it started [s, time.time()].
        samples: [t, x, y, z] rows: the controller's time [s] and the end effector's position,
            world [m].
        ended: Why the stroke stopped growing before the stop, or None.
        last_sequence: The newest frame looked at (taken, or before the start).
    """

    gateway: Gateway
    robot: str
    set_id: str | None
    name: str | None
    started_at: float
    samples: list[list[float]] = field(default_factory=list)
    ended: str | None = None
    last_sequence: int = -1

    def take(self, frames: list[tuple[int, float, list[float]]]) -> None:
        """Take in the frames (sequence, time [s], position [m]) the gateway keeps now, oldest
        first: those after the last one taken."""
        if self.ended is not None or not frames:
            return
        if frames[-1][0] < self.last_sequence:
            self.ended = "the controller restarted (its frames count from 0 again)"
            return
        for sequence, time_s, position in frames:
            if sequence <= self.last_sequence:
                continue
            self.last_sequence = sequence
            if self.samples and time_s <= self.samples[-1][0]:
                self.ended = "the controller's clock went back"
                return
            if len(self.samples) >= MAX_SAMPLES_PER_STROKE:
                self.ended = f"full: {MAX_SAMPLES_PER_STROKE} samples"
                return
            self.samples.append([time_s, *position])


class Recordings:
    """The robots' recordings (thread-safe: the routes call in from the thread pool or the
    event loop, `serve` fills them from the event loop)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active: dict[str, Recording] = {}

    async def serve(self) -> None:
        """Take new frames into the active recordings until cancelled (the app's lifespan)."""
        while True:
            with self._lock:
                active = list(self._active.values())
            for recording in active:
                self._collect(recording)
            await anyio.sleep(POLL_S)

    def _collect(self, recording: Recording) -> None:
        frames = [
            (received.frame.sequence, received.frame.time_s, received.frame.ee_position.tolist())
            for received in recording.gateway.recent_frames(recording.robot)
        ]
        with self._lock:
            recording.take(frames)

    def start(
        self, gateway: Gateway, robot: str, set_id: str | None, name: str | None
    ) -> Recording:
        with self._lock:
            if robot in self._active:
                raise RecordingError(f"{robot!r} is being recorded already: stop that first")
            recording = Recording(gateway, robot, set_id, name, time.time())
            self._active[robot] = recording
            # From now on: the frames before the start are not part of the stroke.
            recent = gateway.recent_frames(robot)
            if recent:
                recording.last_sequence = recent[-1].frame.sequence
        return recording

    def get(self, robot: str) -> Recording | None:
        with self._lock:
            return self._active.get(robot)

    def stop(self, robot: str) -> Recording:
        """End the robot's recording (the frames up to now taken in); RecordingError if none."""
        with self._lock:
            recording = self._active.get(robot)
        if recording is None:
            raise RecordingError(f"{robot!r} is not being recorded")
        self._collect(recording)
        with self._lock:
            self._active.pop(robot, None)
        return recording

    def discard(self, robot: str) -> bool:
        with self._lock:
            return self._active.pop(robot, None) is not None
