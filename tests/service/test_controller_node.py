"""`pds controller` as a real process, driven and disturbed over Zenoh from other processes."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pds.protocol import keys
from pds.protocol.commands import ControlReply
from pds.protocol.state_wire import StateFrame, decode_state, encode_wrench
from pds.protocol.transport import open_session
from pds.server.service.wrench_sessions import RAMP_S, SILENCE_S
from tests.conftest import REPO_ROOT, running_controller

ROBOT = "arm1"
TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"


class Peer:
    """The test's own Zenoh peer: collects state frames and events, sends queries."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(listen=[], connect=[endpoint])
        self.frames: list[StateFrame] = []
        self.events: list[dict] = []
        self._subscribers = [
            self.session.declare_subscriber(
                keys.state(ROBOT), lambda s: self.frames.append(decode_state(s.payload.to_bytes()))
            ),
            self.session.declare_subscriber(
                keys.events(ROBOT), lambda s: self.events.append(json.loads(s.payload.to_bytes()))
            ),
        ]

    def query(self, verb: str, body: dict | None = None) -> ControlReply:
        payload = json.dumps(body).encode() if body is not None else None
        for reply in self.session.get(keys.control(ROBOT, verb), payload=payload, timeout=10.0):
            return ControlReply.model_validate_json(reply.ok.payload.to_bytes())
        raise AssertionError(f"no reply to {verb}")

    def wait_frames(self, count: int, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        target = len(self.frames) + count
        while len(self.frames) < target:
            assert time.monotonic() < deadline, "state frames stopped arriving"
            time.sleep(0.01)

    def saw_event(self, kind: str, timeout_s: float = 5.0) -> bool:
        """Whether an event of `kind` arrives (events travel apart from query replies)."""
        deadline = time.monotonic() + timeout_s
        while not any(e["type"] == kind for e in self.events):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self.session.close()


@pytest.fixture
def controller() -> Iterator[tuple[str, subprocess.Popen[str]]]:
    with running_controller(ROBOT, TASK) as running:
        yield running


@pytest.fixture
def peer(controller: tuple[str, subprocess.Popen[str]]) -> Iterator[Peer]:
    endpoint, _ = controller
    peer = Peer(endpoint)
    deadline = time.monotonic() + 10
    while not peer.frames:
        assert time.monotonic() < deadline, "no state frame from the controller"
        time.sleep(0.02)
    yield peer
    peer.close()


def _pusher(endpoint: str, session: str, force: list[float]) -> subprocess.Popen[str]:
    """Another process that pushes `force` at 200 Hz until killed."""
    script = textwrap.dedent(
        f"""
        import time
        from pds.protocol import keys
        from pds.protocol.state_wire import encode_wrench
        from pds.protocol.transport import open_session
        session = open_session(listen=[], connect=[{endpoint!r}])
        publisher = session.declare_publisher(keys.wrench({ROBOT!r}, {session!r}))
        print("pushing", flush=True)
        sequence = 0
        while True:
            sequence += 1
            publisher.put(encode_wrench(sequence, time.time(), tuple({force!r}) + (0.0, 0.0, 0.0)))
            time.sleep(0.005)
        """
    )
    process = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert process.stdout is not None and "pushing" in process.stdout.readline()
    return process


def test_liveliness_token_announces_the_robot(peer: Peer) -> None:
    replies = list(peer.session.liveliness().get(keys.ALL_ALIVE, timeout=5.0))
    assert [str(r.ok.key_expr) for r in replies] == [keys.alive(ROBOT)]


def test_state_frames_arrive_every_tick_and_status_answers(peer: Peer) -> None:
    peer.wait_frames(1500)
    # One frame per tick, in order. The publisher drops rather than blocks the loop under
    # congestion (seen on this 2-core machine under test load), so gaps are allowed, not
    # reordering; the delivery rate itself is a benchmark figure, not a test.
    sequences = np.array([f.sequence for f in peer.frames[-500:]])
    assert (np.diff(sequences) > 0).all()
    assert len(sequences) >= 0.9 * (sequences[-1] - sequences[0] + 1)
    frame = peer.frames[-1]
    assert frame.q.shape == (7,) and frame.mode == "running"
    assert frame.energy["residual"] <= frame.energy["tolerance"]
    reply = peer.query("status")
    assert reply.ok and reply.status is not None
    assert reply.status.robot == ROBOT and reply.status.mode == "running"


def test_a_push_from_another_process_moves_the_arm_and_stops_when_the_pusher_dies(
    controller: tuple[str, subprocess.Popen[str]], peer: Peer
) -> None:
    endpoint, _ = controller
    opened = peer.query(
        "session", {"action": "open", "session": "hand", "limits": {"max_force_N": 30.0}}
    )
    assert opened.ok, opened.detail
    peer.wait_frames(1500)  # let the arm settle on the attractor
    before = peer.frames[-1].ee_position.copy()
    pusher = _pusher(endpoint, "hand", [0.0, 20.0, 0.0])
    try:
        deadline = time.monotonic() + 10
        while peer.frames[-1].external_wrench[1] < 19.9:
            assert time.monotonic() < deadline, "the push never arrived"
            time.sleep(0.01)
        peer.wait_frames(800)
    finally:
        pusher.kill()
        pusher.wait()
    pushed = peer.frames[-1].ee_position
    assert pushed[1] - before[1] > 0.02  # the arm yields to 20 N
    peer.wait_frames(500)

    forces = np.array([f.external_wrench[1] for f in peer.frames])
    times = np.array([f.time_s for f in peer.frames])
    last_full = int(np.flatnonzero(forces >= 19.99)[-1])
    first_zero = last_full + int(np.flatnonzero(forces[last_full:] == 0.0)[0])
    # In controller time: at most SILENCE_S + RAMP_S (+ one tick) after the last full-force tick.
    assert times[first_zero] - times[last_full] <= SILENCE_S + RAMP_S + 2e-3
    status = peer.query("status").status
    assert status is not None and [s.state for s in status.sessions] == ["silent"]
    assert status.max_passivity_residual_J <= status.passivity_tolerance_J


def test_malformed_wrench_messages_are_counted_and_change_nothing(peer: Peer) -> None:
    assert peer.query("session", {"action": "open", "session": "fuzz"}).ok
    publisher = peer.session.declare_publisher(keys.wrench(ROBOT, "fuzz"))
    good = encode_wrench(1, 0.0, (0.0, 0.0, 5.0, 0.0, 0.0, 0.0))
    publisher.put(good)
    peer.wait_frames(50)
    bad = [
        b"",
        b"garbage",
        good[:-1],
        good + b"\x00",
        b"XXXX" + good[4:],
        encode_wrench(2, 0.0, (float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0)),
        encode_wrench(3, 0.0, (0.0, 1e6, 0.0, 0.0, 0.0, 0.0)),  # above the 30 N default limit
        encode_wrench(1, 0.0, (0.0, 0.0, 9.0, 0.0, 0.0, 0.0)),  # stale sequence
    ]
    for payload in bad:
        publisher.put(payload)
    publisher.put(b"\x00" * 72)  # right size, wrong magic
    peer.session.put(keys.wrench(ROBOT, "never-opened"), good)
    peer.wait_frames(100)
    status = peer.query("status").status
    assert status is not None and status.mode == "running"
    assert status.rejected_wrenches == len(bad) + 2
    (fuzz,) = [s for s in status.sessions if s.session == "fuzz"]
    # Only the first message was taken; the rejects changed nothing (the force then went
    # silent by the watchdog, as no further valid message came).
    assert fuzz.messages == 1 and fuzz.rejected == len(bad) + 1
    assert max(f.external_wrench[2] for f in peer.frames) == 5.0
    assert peer.frames[-1].rejected_wrenches == len(bad) + 2
    assert peer.saw_event("wrench_rejected")
    publisher.undeclare()


def test_invalid_control_requests_are_refused_with_a_detail(peer: Peer) -> None:
    for body, expected in [
        ({"action": "explode"}, "action"),
        ({"action": "open", "session": "bad id!"}, "session"),
        ({"action": "open", "session": "s", "limits": {"max_force_N": -1.0}}, "max_force_N"),
        ({"action": "close", "session": "nobody"}, "no open session"),
    ]:
        reply = peer.query("session", body)
        assert not reply.ok and reply.detail is not None and expected in reply.detail, reply
    for raw in (b"not json", b"[1, 2]"):
        replies = list(peer.session.get(keys.control(ROBOT, "session"), payload=raw, timeout=5.0))
        reply = ControlReply.model_validate_json(replies[0].ok.payload.to_bytes())
        assert not reply.ok and "JSON" in (reply.detail or "")
    status = peer.query("status").status
    assert status is not None and status.rejected_commands == 6 and status.sessions == []


def test_bad_task_file_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "ds: {type: linear, A: [[1, 0, 0], [0, -1, 0], [0, 0, -1]], attractor: [0.5, 0, 0.4]}\n"
    )
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pds.clients.cli",
            "controller",
            "--robot",
            ROBOT,
            "--task",
            str(bad),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 2 and "ds.A" in result.stderr
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pds.clients.cli",
            "controller",
            "--robot",
            "bad/id",
            "--task",
            str(TASK),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 2 and "robot id" in result.stderr


def _task(attractor: list[float], lambda_1: float = 20.0, capacity: float = 10.0) -> dict:
    return {
        "name": f"reach-{attractor}",
        "ds": {"type": "linear", "A": (-1.5 * np.eye(3)).tolist(), "attractor": attractor},
        "controller": {
            "type": "passive_ds",
            "lambdas_Ns_per_m": [lambda_1, 200.0, 200.0],
            "tank": {"capacity_J": capacity, "initial_J": capacity},
        },
    }


def test_task_switch_during_motion_is_paid_from_the_tank_and_completes(peer: Peer) -> None:
    peer.wait_frames(300)  # still moving toward the first attractor
    target = [0.5, -0.1, 0.4]
    reply = peer.query("task", {"task": _task(target)})
    assert reply.ok, reply.detail
    assert reply.detail is not None and "paid" in reply.detail
    assert reply.status is not None and reply.status.task == f"reach-{target}"
    peer.wait_frames(6000)
    final = peer.frames[-1]
    assert np.linalg.norm(final.ee_position - target) < 5e-3
    residuals = [f.energy["residual"] - f.energy["tolerance"] for f in peer.frames]
    assert max(residuals) <= 0.0
    assert peer.saw_event("task_switched")


def test_a_switch_the_tank_cannot_pay_is_refused_and_changes_nothing(peer: Peer) -> None:
    peer.wait_frames(200)
    # λ_1 = 400 N·s/m toward a far attractor: ~0.5·400·1.5·(0.4 m)² ≈ 48 J of new storage.
    reply = peer.query("task", {"task": _task([0.3, 0.3, 0.6], lambda_1=400.0)})
    assert not reply.ok and reply.detail is not None and "refused" in reply.detail
    assert reply.status is not None and reply.status.task == "linear_conservative"
    assert peer.saw_event("change_refused")


def test_gain_change_and_invalid_requests(peer: Peer) -> None:
    peer.wait_frames(2000)
    reply = peer.query("gains", {"lambdas_Ns_per_m": [30.0, 150.0, 150.0]})
    assert reply.ok, reply.detail
    points = [{"at": 0.0, "lambdas_Ns_per_m": [30.0]}, {"at": 1.0, "lambdas_Ns_per_m": [45.0]}]
    scheduled = peer.query("gains", {"schedule": {"variable": "time", "points": points}})
    assert scheduled.ok, scheduled.detail
    for verb, body, expected in [
        ("gains", {"lambdas_Ns_per_m": [-1.0]}, "lambdas_Ns_per_m"),
        ("gains", {"capacity": 3.0}, "capacity"),
        ("task", {"task": {"ds": {"type": "linear"}}}, "ds"),
        ("task", {"spec": {}}, "task"),
    ]:
        bad = peer.query(verb, body)
        assert not bad.ok and bad.detail is not None and expected in bad.detail, bad
    peer.wait_frames(200)
    status = peer.query("status").status
    assert status is not None and status.mode == "running" and status.rejected_commands == 4


def test_hold_then_resume(peer: Peer) -> None:
    peer.wait_frames(300)
    assert peer.query("hold").ok
    peer.wait_frames(300)
    assert peer.frames[-1].mode == "holding"
    assert peer.query("task", {"task": _task([0.5, 0.0, 0.4])}).detail == (
        "task: the robot is holding; resume first"
    )
    resumed = peer.query("resume")
    assert resumed.ok, resumed.detail
    peer.wait_frames(3000)
    assert peer.frames[-1].mode == "running"
    assert max(f.energy["residual"] - f.energy["tolerance"] for f in peer.frames) <= 0.0


def test_robot_link_client_and_pds_perturb(
    controller: tuple[str, subprocess.Popen[str]], peer: Peer, tmp_path: Path
) -> None:
    """The typed client (base install only) and the `pds perturb` / `pds state` verbs."""
    from pds.clients.robot_link import ControllerRefusedError, RobotLink
    from pds.protocol.commands import SessionLimits

    endpoint, _ = controller
    with RobotLink.connect(ROBOT, [endpoint]) as link:
        assert link.status().mode == "running"
        frames = list(link.states(count=5))
        assert [f.sequence % 20 for f in frames] == [0] * 5  # the 50 Hz stream
        with link.open_perturbation(SessionLimits(max_force_N=15.0)) as push:
            for _ in range(40):
                push.send((0.0, 0.0, 10.0, 0.0, 0.0, 0.0))
                time.sleep(0.005)
            assert [s.session for s in link.status().sessions] == [push.name]
        assert link.status().sessions == []
        with pytest.raises(ControllerRefusedError, match="no open session"):
            link.request("session", {"action": "close", "session": "nobody"})
    assert max(f.external_wrench[2] for f in peer.frames) == 10.0

    profile = tmp_path / "push.yaml"
    profile.write_text(
        "profiles:\n  - {type: step, start_s: 0.1, end_s: 0.6, force: [0.0, -12.0, 0.0]}\n"
    )
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pds.clients.cli",
            "perturb",
            "--robot",
            ROBOT,
            "--connect",
            endpoint,
            str(profile),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["peak_force_N"] == pytest.approx(12.0)
    assert min(f.external_wrench[1] for f in peer.frames) == -12.0

    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pds.clients.cli",
            "state",
            "--robot",
            ROBOT,
            "--connect",
            endpoint,
            "--count",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(lines) == 3 and set(lines[0]) >= {"sequence", "q", "energy", "ee_position"}


def test_resume_far_from_the_attractor_with_a_small_tank_climbs_back(peer: Peer) -> None:
    """Pushed 0.2 m away during a hold, the task's potential (≈ 0.6 J) exceeds the 0.3 J tank.
    The resume is made with a λ_1 the tank affords; λ_1 climbs back as the arm closes in, and
    the arm reaches the attractor, passively."""
    attractor = [0.55, 0.0, 0.35]
    switched = peer.query("task", {"task": _task(attractor, capacity=0.3)})
    assert switched.ok, switched.detail
    peer.wait_frames(4000)
    assert peer.query("hold").ok
    opened = peer.query("session", {"action": "open", "session": "mover", "limits": {}})
    assert opened.ok, opened.detail
    publisher = peer.session.declare_publisher(keys.wrench(ROBOT, "mover"))
    for sequence in range(1, 301):  # 20 N along +y for 1.5 s
        publisher.put(encode_wrench(sequence, time.time(), (0.0, 20.0, 0.0, 0.0, 0.0, 0.0)))
        time.sleep(0.005)
    publisher.undeclare()
    peer.wait_frames(1500)  # the watchdog ramps the force out; the hold damps the motion
    away = peer.frames[-1].ee_position
    distance = float(np.linalg.norm(away - attractor))
    assert distance > 0.15, f"the push moved the arm only {distance:.3f} m"
    # λ_1 V_C(x) with V_C = ½·1.5·d²: well above what the tank holds.
    assert 20.0 * 0.75 * distance**2 > 0.3 + 0.1
    resumed = peer.query("resume")
    assert resumed.ok, resumed.detail
    deadline = time.monotonic() + 30
    while np.linalg.norm(peer.frames[-1].ee_position - attractor) > 5e-3:
        assert time.monotonic() < deadline, peer.frames[-1].ee_position
        time.sleep(0.1)
    assert max(f.energy["residual"] - f.energy["tolerance"] for f in peer.frames) <= 0.0
