"""The fleet client against Zenoh peers of the test's own: the newest frame per robot,
liveliness, events, and queries that raise typed errors instead of returning None."""

from __future__ import annotations

import json
import struct
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from pds.clients.sdk.fleet import (
    ControllerRefusedError,
    Fleet,
    InvalidReplyError,
    QueryTimeoutError,
    RobotUnreachableError,
    UnsupportedVerbError,
)
from pds.clients.sdk.zenoh_session import open_session
from pds.protocol import keys
from pds.protocol.commands import ControlReply
from pds.protocol.state_wire import StateEncoder
from tests.api.fakes import controller_status
from tests.conftest import free_port


def _frame(sequence: int) -> bytes:
    blocks = (
        np.zeros(7),
        np.zeros(7),
        np.zeros(7),
        np.array([0.5, 0.0, 0.4]),
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.zeros(6),
        np.zeros(6),
        np.zeros(3),
        np.array([0.5, 0.0, 0.4]),
        (0.0,),
        np.zeros(11),
        np.full(8, np.nan),  # no contact
    )
    return StateEncoder(7).encode(sequence, sequence * 1e-3, 0, 0, 0, 0, blocks)


def _wait_for(condition: Callable[[], object], what: str) -> None:
    deadline = time.monotonic() + 20
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def _wait_for_subscriber(session: zenoh.Session, key: str) -> None:
    publisher = session.declare_publisher(key)
    try:
        _wait_for(lambda: publisher.matching_status.matching, f"a subscriber of {key}")
    finally:
        publisher.undeclare()


@pytest.fixture
def network() -> Iterator[tuple[zenoh.Session, Fleet]]:
    """A listening peer standing in for the controllers, and a fleet connected to it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robots = open_session([endpoint], [], None)
    fleet = Fleet.connect([endpoint], None, timeout_s=1.0)
    try:
        # A put before the fleet's subscribers have reached this side is lost: wait for them.
        for key in (keys.events("probe"), keys.state_decimated("probe")):
            _wait_for_subscriber(robots, key)
        yield robots, fleet
    finally:
        fleet.close()
        robots.close()


def test_the_newest_frame_of_each_robot_wins_and_liveliness_is_followed(
    network: tuple[zenoh.Session, Fleet],
) -> None:
    robots, fleet = network
    token = robots.liveliness().declare_token(keys.alive("arm1"))
    _wait_for(lambda: fleet.alive() == {"arm1"}, "arm1's token")
    for sequence in range(1, 51):
        robots.put(keys.state_decimated("arm1"), _frame(sequence))
    robots.put(keys.state_decimated("arm2"), _frame(7))
    _wait_for(lambda: set(fleet.frames()) == {"arm1", "arm2"}, "both robots' frames")
    _wait_for(lambda: fleet.latest("arm1").frame.sequence == 50, "arm1's newest frame")
    assert fleet.latest("arm2").frame.sequence == 7 and fleet.latest("arm3") is None
    token.undeclare()
    _wait_for(lambda: fleet.alive() == set(), "arm1's token to go")


def test_a_frame_of_another_wire_version_is_not_kept_and_says_why(
    network: tuple[zenoh.Session, Fleet],
) -> None:
    robots, fleet = network
    old = struct.pack("<4sHHB3xIQd", b"PDSS", 2, 7, 0, 0, 1, 0.001) + bytes(8 * 49)
    robots.put(keys.state_decimated("old"), old)
    _wait_for(lambda: fleet.wire_error("old"), "the version error")
    assert fleet.latest("old") is None
    assert "wire version 2; this reader reads version 5" in (fleet.wire_error("old") or "")


def test_events_are_kept_per_robot_numbered_across_robots(
    network: tuple[zenoh.Session, Fleet],
) -> None:
    robots, fleet = network
    for robot in ("arm1", "arm2", "arm1"):
        event = {"type": "hold", "robot": robot, "time_s": 1.0, "detail": "holding"}
        robots.put(keys.events(robot), json.dumps(event))
    robots.put(keys.events("arm1"), b"not an event")
    _wait_for(lambda: len(fleet.events_after("arm1", 0)) == 2, "arm1's events")
    numbers = [number for number, _event in fleet.events_after("arm1", 0)]
    assert numbers[0] < numbers[1] and fleet.events_after("arm1", numbers[-1]) == []
    assert [event.type for _n, event in fleet.events_after("arm2", 0)] == ["hold"]


def test_queries_raise_typed_errors(network: tuple[zenoh.Session, Fleet]) -> None:
    robots, fleet = network
    kept: list[zenoh.Query] = []  # a stuck controller: its queries are never answered
    lock = threading.Lock()

    def refuse(query: zenoh.Query) -> None:
        reply = ControlReply(ok=False, detail="hold: the controller is in fault", status=None)
        query.reply(query.key_expr, reply.model_dump_json())

    def accept(query: zenoh.Query) -> None:
        reply = ControlReply(ok=True, status=controller_status("arm1"))
        query.reply(query.key_expr, reply.model_dump_json())

    def keep(query: zenoh.Query) -> None:
        with lock:
            kept.append(query)

    queryables = [
        robots.declare_queryable(keys.control("arm1", "status"), accept),
        robots.declare_queryable(keys.control("arm1", "hold"), refuse),
        robots.declare_queryable(
            keys.control("arm1", "resume"), lambda q: q.reply(q.key_expr, b"nonsense")
        ),
        robots.declare_queryable(keys.control("stuck", "status"), keep),
    ]
    # The queryables reach the fleet's side through the link: wait until one answers.
    _wait_for(lambda: _answers(fleet), "the status queryable")
    assert fleet.status("arm1").robot == "arm1"
    with pytest.raises(ControllerRefusedError, match="in fault") as refused:
        fleet.hold("arm1")
    assert refused.value.kind == "refused" and refused.value.detail.endswith("in fault")
    with pytest.raises(InvalidReplyError, match="'resume' with no valid reply"):
        fleet.resume("arm1")
    with pytest.raises(RobotUnreachableError, match="nothing answers pds/arm9/control/status"):
        fleet.status("arm9")
    with pytest.raises(QueryTimeoutError, match=r"no reply within 1 s"):
        fleet.status("stuck")
    with pytest.raises(UnsupportedVerbError, match="control verb"):
        fleet.request("arm1", "reboot")
    for queryable in queryables:
        queryable.undeclare()


def _answers(fleet: Fleet) -> bool:
    try:
        fleet.status("arm1")
    except RobotUnreachableError:
        return False
    return True
