"""RobotLink against a real controller: a slow reader gets the newest frames, not a backlog;
and the wire version is checked on connect."""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator

import pytest

from pds.clients.sdk.fleet import RobotUnreachableError, WireVersionError
from pds.clients.sdk.robot_link import STATES_KEPT, RobotLink
from pds.clients.sdk.zenoh_session import open_session
from pds.protocol import keys
from tests.conftest import REPO_ROOT, Credentials, as_role, free_port, running_controller

ROBOT = "arm1"
TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"


def test_a_slow_reader_gets_a_frame_near_the_controllers_latest(credentials: Credentials) -> None:
    with (
        running_controller(ROBOT, TASK, credentials) as (endpoint, _process),
        RobotLink.connect(ROBOT, [endpoint], as_role(credentials, "observer")) as link,
    ):
        newest = [-1]  # the newest sequence this process received, beside the reader's queue

        def on_sample(sample: object) -> None:
            newest[0] = struct.unpack_from("<Q", sample.payload.to_bytes(), 16)[0]  # type: ignore[attr-defined]

        watcher = link.session.declare_subscriber(keys.state(ROBOT), on_sample)
        gaps = []
        try:
            stream = link.states(decimated=False)
            for _ in range(8):
                frame = next(stream)
                gaps.append(newest[0] - frame.sequence)
                time.sleep(0.25)  # a slow reader: 250 frames arrive meanwhile
            stream.close()
        finally:
            watcher.undeclare()
    # Frames are read from the newest STATES_KEPT: a reader that had kept the oldest would be
    # hundreds of ticks behind after the first sleep, and further behind at every read.
    assert max(gaps[1:]) <= 4 * STATES_KEPT, gaps


@pytest.fixture
def old_controller() -> Iterator[str]:
    """A peer publishing wire-version-2 frames (424 bytes) as robot "old", as a controller of
    the previous release would."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session([endpoint], [], None)
    stop = threading.Event()
    frame = struct.pack("<4sHHB3xIQd", b"PDSS", 2, 7, 0, 0, 1, 0.001) + bytes(8 * 49)

    def publish() -> None:
        while not stop.wait(0.02):
            session.put(keys.state_decimated("old"), frame)

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        yield endpoint
    finally:
        stop.set()
        publisher.join(timeout=5)
        session.close()


def test_connecting_to_a_controller_of_another_wire_version_fails_clearly(
    old_controller: str,
) -> None:
    with pytest.raises(WireVersionError, match="wire version 2; this reader reads version 5"):
        RobotLink.connect("old", [old_controller], None)


def test_connecting_to_a_robot_that_publishes_nothing_fails_clearly(old_controller: str) -> None:
    with pytest.raises(RobotUnreachableError, match="no frame from 'nobody'"):
        RobotLink.connect("nobody", [old_controller], None, timeout_s=0.5)
