"""`pds controller` as a real process, driven and disturbed over Zenoh from other processes."""

from __future__ import annotations

import json
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pds.clients.deploy.launcher import ChildProcess, launch
from pds.protocol import keys
from pds.protocol.commands import SessionGrant
from pds.protocol.state_wire import WRENCH_SIZE, WrenchSigner, encode_wrench
from pds.server.service.wrench_session import RAMP_S, SILENCE_S
from tests.conftest import (
    REPO_ROOT,
    Credentials,
    as_role,
    run_pds,
    running_controller,
    zenoh_args,
)
from tests.service.peer import ROBOT, SEAL_TO, Peer

TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"


@pytest.fixture
def controller(credentials: Credentials) -> Iterator[tuple[str, ChildProcess]]:
    with running_controller(ROBOT, TASK, credentials) as running:
        yield running


@pytest.fixture
def peer(controller: tuple[str, ChildProcess], credentials: Credentials) -> Iterator[Peer]:
    endpoint, _ = controller
    peer = Peer(endpoint, credentials)
    deadline = time.monotonic() + 10
    while not peer.frames:
        assert time.monotonic() < deadline, "no state frame from the controller"
        time.sleep(0.02)
    yield peer
    peer.close()


def _pusher(
    endpoint: str, credentials: Credentials, grant: SessionGrant, force: list[float]
) -> ChildProcess:
    """Another process that pushes `force` at 200 Hz through `grant`'s session until killed."""
    script = textwrap.dedent(
        f"""
        import time
        from pds.clients.sdk.zenoh_session import open_session
        from pds.protocol.state_wire import WrenchSigner, encode_wrench
        from pds.protocol.transport import ZenohCredentials
        credentials = ZenohCredentials.load({str(credentials["perturber"])!r})
        session = open_session([], [{endpoint!r}], credentials, client=True)
        publisher = session.declare_publisher({grant.wrench_key!r})
        signer = WrenchSigner({grant.key!r}, {ROBOT!r}, {grant.session!r})
        print("pushing", flush=True)
        sequence = 0
        while True:
            sequence += 1
            wrench = tuple({force!r}) + (0.0, 0.0, 0.0)
            publisher.put(encode_wrench(sequence, time.time(), wrench, signer))
            time.sleep(0.005)
        """
    )
    process = launch("the pusher", [sys.executable, "-c", script])
    process.wait_for_line("pushing")
    return process


def _signed(grant: SessionGrant, sequence: int, wrench: tuple[float, ...]) -> bytes:
    return encode_wrench(sequence, 0.0, wrench, WrenchSigner(grant.key, ROBOT, grant.session))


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
    # The task's DS as the frame carries it: f(x) = -1.5 (x - x*) for this task.
    attractor = np.array([0.55, 0.0, 0.35])
    assert frame.attractor.tolist() == attractor.tolist()
    offset = frame.ee_position - attractor
    assert frame.distance_to_attractor_m == pytest.approx(np.linalg.norm(offset), abs=1e-12)
    np.testing.assert_allclose(frame.ds_velocity, -1.5 * offset, atol=1e-12)
    assert frame.passive and frame.task_revision == 0
    reply = peer.query("status")
    assert reply.ok and reply.status is not None
    assert reply.status.robot == ROBOT and reply.status.mode == "running"


def test_a_push_from_another_process_moves_the_arm_and_stops_when_the_pusher_dies(
    controller: tuple[str, ChildProcess], peer: Peer, credentials: Credentials
) -> None:
    endpoint, _ = controller
    grant = peer.open_session(max_force_N=30.0)
    peer.wait_frames(1500)  # let the arm settle on the attractor
    before = peer.frames[-1].ee_position.copy()
    pusher = _pusher(endpoint, credentials, grant, [0.0, 20.0, 0.0])
    try:
        deadline = time.monotonic() + 10
        while peer.frames[-1].external_wrench[1] < 19.9:
            assert time.monotonic() < deadline, "the push never arrived"
            time.sleep(0.01)
        peer.wait_frames(800)
    finally:
        pusher.kill()
        pusher.stop()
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
    # The push is the loop's virtual force port (Jᵀ F in the torque written, no simulator
    # port): its work is in the audit as supplied energy, and the session booked it alike.
    supplied = peer.frames[-1].energy["supplied"] - peer.frames[0].energy["supplied"]
    (session,) = status.sessions
    assert supplied > 0.05 and session.work_J > 0.05
    assert abs(supplied - session.work_J) < 0.05 * session.work_J + 1e-3
    assert all(f.energy["drawup"] <= f.energy["tolerance"] for f in peer.frames)


def test_malformed_wrench_messages_are_counted_and_change_nothing(peer: Peer) -> None:
    grant = peer.open_session()
    publisher = peer.session.declare_publisher(grant.wrench_key)
    good = _signed(grant, 1, (0.0, 0.0, 5.0, 0.0, 0.0, 0.0))
    publisher.put(good)
    peer.wait_frames(50)
    stranger = SessionGrant(**{**grant.model_dump(), "key": "A" * 43})
    bad = [
        b"",
        b"garbage",
        good[:-1],
        good + b"\x00",
        b"XXXX" + good[4:],  # the tag no longer matches
        _signed(stranger, 2**64 - 1, (0.0, 30.0, 0.0, 0.0, 0.0, 0.0)),  # not the session's key
        _signed(grant, 2, (float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0)),
        _signed(grant, 3, (0.0, 1e6, 0.0, 0.0, 0.0, 0.0)),  # above the 30 N default limit
        _signed(grant, 4, (0.0, 0.0, 0.0, 1e300, 0.0, 0.0)),  # above the 5 N m default limit
        _signed(grant, 1, (0.0, 0.0, 9.0, 0.0, 0.0, 0.0)),  # stale sequence
    ]
    for payload in bad:
        publisher.put(payload)
    publisher.put(b"\x00" * WRENCH_SIZE)  # right size, wrong tag
    peer.session.put(keys.wrench(ROBOT, "0123456789abcdef"), good)  # no such session
    peer.wait_frames(100)
    status = peer.query("status").status
    assert status is not None and status.mode == "running"
    assert status.rejected_wrenches == len(bad) + 2
    assert status.rejects == {
        "malformed": 4,
        "bad_tag": 3,
        "non_finite": 1,
        "over_limit": 2,
        "stale_sequence": 1,
        "unknown_session": 1,
    }
    (fuzz,) = status.sessions
    # Only the first message was taken; the rejects changed nothing (the force then went
    # silent by the watchdog, as no further valid message came). A sequence of 2⁶⁴−1 under a
    # wrong key did not lock the session: a later valid message is taken.
    assert fuzz.messages == 1 and fuzz.rejected == len(bad) + 1
    assert max(f.external_wrench[2] for f in peer.frames) == 5.0
    assert max(abs(f.external_wrench[3]) for f in peer.frames) == 0.0
    assert peer.frames[-1].rejected_wrenches == len(bad) + 2
    publisher.put(_signed(grant, 5, (0.0, 0.0, 6.0, 0.0, 0.0, 0.0)))
    peer.wait_frames(50)  # it ramps in again over 30 ms
    assert max(f.external_wrench[2] for f in peer.frames) == 6.0
    assert peer.saw_event("wrench_rejected")
    assert all(grant.session not in e["detail"] for e in peer.events)  # ids stay private
    publisher.undeclare()


def test_invalid_control_requests_are_refused_with_a_detail(peer: Peer) -> None:
    for body, expected in [
        ({"action": "explode"}, "action"),
        ({"action": "open", "session": "chosen"}, "session"),  # ids are the controller's
        ({"action": "open", "limits": {"max_force_N": -1.0}}, "max_force_N"),
        ({"action": "open", "limits": {"max_torque_Nm": 1e300}}, "max_torque_Nm"),
        ({"action": "close", "session": "0123456789abcdef", "proof": "A" * 43}, "no open session"),
    ]:
        reply = peer.query("session", body)
        assert not reply.ok and reply.detail is not None and expected in reply.detail, reply
    for raw, expected in [
        (b"not json", "not JSON"),
        (b"[1, 2]", "expected a JSON object"),
        (b"[" * 1000, "nested deeper"),
        (b'{"action": "open", "limits": {"max_force_N": NaN}}', "non-finite"),
        (b" " * 5000, "more than the 4096 accepted"),
    ]:
        reply = peer.query_raw("session", raw)
        assert not reply.ok and expected in (reply.detail or ""), reply
    status = peer.query("status").status
    assert status is not None and status.rejected_commands == 10 and status.sessions == []
    assert status.rejects == {
        "invalid": 5,
        "bad_key": 1,
        "not_json": 1,
        "too_deep": 1,
        "non_finite": 1,
        "oversized": 1,
    }


def test_bad_task_file_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "ds: {type: linear, A: [[1, 0, 0], [0, -1, 0], [0, 0, -1]], attractor: [0.5, 0, 0.4]}\n"
    )
    result = run_pds("controller", "--robot", ROBOT, "--task", str(bad))
    assert result.returncode == 2 and "ds.A" in result.stderr
    result = run_pds("controller", "--robot", "bad/id", "--task", str(TASK))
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
    # One new revision, from the first frame with the new attractor on.
    switched = next(i for i, f in enumerate(peer.frames) if f.attractor.tolist() == target)
    assert {f.task_revision for f in peer.frames[:switched]} == {0}
    assert {f.task_revision for f in peer.frames[switched:]} == {1}
    assert final.distance_to_attractor_m < 5e-3 and final.passive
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
    peer.wait_frames(50)
    assert peer.frames[-1].task_revision == 2  # one per gain change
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
    assert peer.frames[-1].task_revision == 1  # the hold changed nothing, the resume did
    assert max(f.energy["residual"] - f.energy["tolerance"] for f in peer.frames) <= 0.0


def test_robot_link_client_and_pds_perturb(
    controller: tuple[str, ChildProcess],
    peer: Peer,
    tmp_path: Path,
    credentials: Credentials,
) -> None:
    """The typed client (base install only) and the `pds perturb` / `pds state` verbs."""
    from pds.clients.sdk.robot_link import ControllerRefusedError, LinkError, RobotLink
    from pds.protocol.commands import SessionLimits

    endpoint, _ = controller
    with RobotLink.connect(ROBOT, [endpoint], as_role(credentials, "perturber")) as link:
        assert link.status().mode == "running"
        frames = list(link.states(count=5))
        assert [f.sequence % 20 for f in frames] == [0] * 5  # the 50 Hz stream
        with link.open_perturbation(SessionLimits(max_force_N=15.0), label="pusher") as push:
            for _ in range(40):
                push.send((0.0, 0.0, 10.0, 0.0, 0.0, 0.0))
                time.sleep(0.005)
            assert [s.label for s in link.status().sessions] == ["pusher"]
            assert push.status().messages == 40
        assert link.status().sessions == []
        with pytest.raises(ControllerRefusedError, match="no open session"):
            link.request("session", {"action": "close", "session": push.name, "proof": "A" * 43})
        # A perturbation credential opens sessions and pushes, nothing more.
        with pytest.raises(LinkError, match="may these credentials use this verb"):
            link.hold()
    assert max(f.external_wrench[2] for f in peer.frames) == 10.0

    profile = tmp_path / "push.yaml"
    profile.write_text(
        "profiles:\n  - {type: step, start_s: 0.1, end_s: 0.6, force: [0.0, -12.0, 0.0]}\n"
    )
    result = run_pds(
        "perturb",
        "--robot",
        ROBOT,
        "--connect",
        endpoint,
        *zenoh_args(credentials, "perturber"),
        str(profile),
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["peak_force_N"] == pytest.approx(12.0)
    assert min(f.external_wrench[1] for f in peer.frames) == -12.0

    result = run_pds(
        "state",
        "--robot",
        ROBOT,
        "--connect",
        endpoint,
        *zenoh_args(credentials, "observer"),
        "--count",
        "3",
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
    grant = peer.open_session()
    publisher = peer.session.declare_publisher(grant.wrench_key)
    for sequence in range(1, 301):  # 20 N along +y for 1.5 s
        publisher.put(_signed(grant, sequence, (0.0, 20.0, 0.0, 0.0, 0.0, 0.0)))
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


def test_a_session_is_held_to_its_torque_limit_and_its_energy_budget(peer: Peer) -> None:
    """Findings 3 and 4: 200 N·m passed a "1 N" session (only the force was checked) and moved
    the arm 13 cm; a 1 J budget let 478.8 J through (the force faded over 30 ms). Now the
    torque is limited too, and the budget is a hard bound: the wrench is scaled within the
    tick so that the work never exceeds it."""
    weak = peer.open_session(max_force_N=1.0)
    publisher = peer.session.declare_publisher(weak.wrench_key)
    for sequence in range(1, 201):
        publisher.put(_signed(weak, sequence, (0.0, 0.0, 0.0, 0.0, 200.0, 0.0)))
        time.sleep(0.002)
    peer.wait_frames(300)
    assert max(abs(f.external_wrench[4]) for f in peer.frames) == 0.0  # nothing was applied
    weak_status = peer.query("session", peer.owner(weak, "inspect")).session
    assert weak_status is not None and (weak_status.messages, weak_status.rejected) == (0, 200)
    publisher.undeclare()

    strong = peer.open_session(max_force_N=200.0, energy_budget_J=1.0)
    publisher = peer.session.declare_publisher(strong.wrench_key)
    for sequence in range(1, 401):  # 200 N for up to 2 s: the budget runs out well before
        publisher.put(_signed(strong, sequence, (0.0, 200.0, 0.0, 0.0, 0.0, 0.0)))
        time.sleep(0.005)
    publisher.undeclare()
    peer.wait_frames(200)
    reply = peer.query("session", peer.owner(strong, "inspect"))
    assert reply.ok and reply.session is not None
    assert reply.session.state == "exhausted"
    assert 0.99 < reply.session.work_J <= 1.0 + 1e-6, reply.session.work_J
    # Once spent, zero at once: no frame after the one that spent it applies any force.
    forces = np.array([f.external_wrench[1] for f in peer.frames])
    last = int(np.flatnonzero(forces > 0.0)[-1])
    assert (forces[last + 1 :] == 0.0).all() and forces[last + 1 :].size > 100
    status = peer.query("status").status
    assert status is not None and status.rejects.get("over_limit") == 200
    assert status.rejects.get("budget_spent", 0) > 0
    assert status.max_passivity_residual_J <= status.passivity_tolerance_J


FLOOD_OPENS = 1000


def test_sessions_are_capped_and_a_flood_of_opens_leaves_the_loop_ticking(peer: Peer) -> None:
    """Finding 6: 3000 sessions opened with no token dropped the loop to 111 Hz. Now a robot
    takes 16, the rest of a flood of 1000 are refused, and the loop keeps ticking: at least
    250 Hz over the flood, twice the collapse's rate and far below the 1 kHz it keeps alone (a
    fresh-clone run measured 499 Hz over a 3000-open flood on a busy 2-core machine, so the
    bound is on the collapse, not on the machine)."""
    from pds.server.service.session_bounds import MAX_OPEN_SESSIONS

    before = peer.query("status").status
    assert before is not None
    started = time.monotonic()
    refused = 0
    for _ in range(FLOOD_OPENS):
        reply = peer.query("session", {"action": "open", "label": "flood", "seal_to": SEAL_TO})
        refused += not reply.ok
    elapsed = time.monotonic() - started
    after = peer.query("status").status
    assert after is not None
    assert len(after.sessions) == MAX_OPEN_SESSIONS and refused == FLOOD_OPENS - MAX_OPEN_SESSIONS
    assert after.rejects.get("session_cap") == refused
    ticks = after.sequence - before.sequence
    assert ticks >= 250 * elapsed, f"{ticks} ticks in {elapsed:.1f} s"
