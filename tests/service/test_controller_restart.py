"""A restarted simulated controller (`pds up` restarts one that dies, `--start-held` with a
`--start-note`) starts where it is told to (`--initial-q`, `--initial-dq`: its last published
state), and its restart event and status say whether the simulation resumed or was reset to
the task's start pose. Real controller processes; `tests/clients/test_up.py` kills one under
`pds up`."""

from __future__ import annotations

import numpy as np
import pytest

from pds.protocol.task import load_task
from pds.server.control.robot_model import RobotModel
from pds.server.control.start_pose import start_configuration
from tests.conftest import REPO_ROOT, Credentials, run_pds, running_controller
from tests.service.peer import ROBOT, Peer

TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"
NOTE = "restarted by the test"


def _started(endpoint: str, credentials: Credentials) -> tuple[Peer, str]:
    """A peer with the controller's first frames, and the note of its start (its status's, as
    its restart event's: published before any peer connects here)."""
    peer = Peer(endpoint, credentials, full_rate=False)
    peer.wait_frames(5)
    reply = peer.query("status")
    assert reply.ok and reply.status is not None
    assert reply.status.mode == "holding" and reply.status.note is not None
    return peer, reply.status.note


def test_given_its_last_state_the_simulation_resumes_there_and_says_so(
    credentials: Credentials,
) -> None:
    robot = RobotModel()
    q = robot.home_q_rad + np.array([0.3, -0.2, 0.1, 0.25, -0.1, 0.2, 0.0])
    flags = [
        *("--start-held", "--start-note", NOTE),
        f"--initial-q={','.join(repr(float(v)) for v in q)}",
        f"--initial-dq={','.join('0' for _ in q)}",
    ]
    with running_controller(ROBOT, TASK, credentials, *flags) as (endpoint, _process):
        peer, note = _started(endpoint, credentials)
        try:
            first = peer.frames[0]
        finally:
            peer.close()
    assert note == f"{NOTE}; the simulation resumed from the arm's last published state"
    # Held, gravity compensated and damped: where it was put, not at the task's start pose.
    assert np.abs(first.q - q).max() < 1e-3
    start = robot.forward_position(start_configuration(robot, load_task(TASK).start))
    assert np.linalg.norm(first.ee_position - robot.forward_position(q)) < 1e-3
    assert np.linalg.norm(first.ee_position - start) > 0.1


def test_without_a_last_state_the_note_says_the_simulation_was_reset(
    credentials: Credentials,
) -> None:
    flags = ("--start-held", "--start-note", NOTE)
    with running_controller(ROBOT, TASK, credentials, *flags) as (endpoint, _process):
        peer, note = _started(endpoint, credentials)
        peer.close()
    assert note == (
        f"{NOTE}; the simulation was reset to the task's start pose (no last state to resume from)"
    )


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--initial-q=1,2"], "--initial-q: expected 7 finite comma-separated numbers"),
        (["--initial-q=a,b"], "--initial-q: expected 7 comma-separated numbers"),
        (["--initial-dq=0,0,0,0,0,0,0"], "--initial-dq: give --initial-q too"),
    ],
)
def test_a_bad_initial_state_is_refused_with_what_is_accepted(
    flags: list[str], message: str
) -> None:
    result = run_pds("controller", "--robot", ROBOT, "--no-zenoh-auth", *flags)
    assert result.returncode == 2
    assert message in result.stderr, result.stderr
