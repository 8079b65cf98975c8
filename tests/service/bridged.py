"""The bridged pair of the bridge tests: `pds controller --backend bridge` and `pds
fake-robot` on loopback (`pds bench bridge-loop`'s pair, on the tests' task and limits), and
what the tests read of it."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path

from pds.clients.bench.bridge_loop import BridgedPair, bridged_pair
from pds.clients.sdk.robot_link import RobotLink
from pds.protocol.state_wire import StateFrame
from tests.conftest import REPO_ROOT

ROBOT = "bridged1"
TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"
RATE_LIMIT_NM_PER_S = 1000.0
RELAXED_MS = 40
"""The watchdog and stale limit of the stall tests: below the 50 ms stall they inject, which
must hold."""
TOLERANT_MS = 250
"""The watchdog and stale limit of the runs that are not about them: this shared VM stalls
every loop for milliseconds on its own (`pds bench bridge-loop`'s floor: 4 ms in 10 s), and
for tens of ms at worse times (a bridged run held at 40 ms in a fresh-clone run), and either
side would then hold."""


def bridged(
    folder: Path,
    *driver_args: str,
    watchdog_ms: int = TOLERANT_MS,
    stale_ms: float = TOLERANT_MS,
    robot_model: str = "iiwa14",
    bridge_auth: bool = True,
    before_driver: Callable[[tuple[str, int]], None] | None = None,
) -> contextlib.AbstractContextManager[BridgedPair]:
    """The bridged pair of `pds bench bridge-loop`, on the tests' task and limits."""
    return bridged_pair(
        folder,
        "--torque-rate-limit",
        str(RATE_LIMIT_NM_PER_S),
        *driver_args,
        task=TASK,
        robot=ROBOT,
        watchdog_ms=watchdog_ms,
        stale_ms=stale_ms,
        robot_model=robot_model,
        bridge_auth=bridge_auth,
        before_driver=before_driver,
    )


def frames_until(link: RobotLink, seconds: float) -> list[StateFrame]:
    """The frames the link receives until controller time `seconds` [s]."""
    frames = []
    for frame in link.states(keep=1000):
        frames.append(frame)
        if frame.time_s >= seconds:
            return frames
    raise AssertionError("the stream ended")


def problem(link: RobotLink) -> str | None:
    """Why the controller's backend cannot drive the robot now (None: it can)."""
    status = link.status()
    assert status.backend is not None
    return status.backend.problem


def until(probe: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
    """Wait until `probe()`; a failure naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not probe():
        assert time.monotonic() < deadline, f"no {what} within {timeout_s:g} s"
        time.sleep(0.01)
