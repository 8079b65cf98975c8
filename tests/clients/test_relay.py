"""`pds relay` between a real controller (MuJoCo) and clients, every part a process of its own
over Zenoh on loopback, with the deployment's credentials and access rules.

The test process joins both sides at once: directly at the controller (the reference) and
through the relay, so that the relay's effect is measured against the same frames, by their
sequence numbers.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from pds.clients.deploy.launcher import ChildProcess
from pds.clients.sdk.fleet import Fleet
from pds.clients.sdk.relay_client import RelayUnreachableError, ask_relay
from pds.clients.sdk.robot_link import RobotLink
from pds.clients.sdk.zenoh_session import ConnectError, open_session
from pds.protocol import keys
from pds.protocol.commands import SessionLimits
from pds.protocol.relay_wire import NetworkUpdate, RelayStatus
from pds.protocol.transport import ZenohCredentials
from tests.conftest import (
    REPO_ROOT,
    Credentials,
    as_role,
    run_pds,
    running_controller,
    running_relay,
)

ROBOT = "arm1"
TASK = REPO_ROOT / "examples" / "tasks" / "linear_conservative.yaml"
PERFECT = NetworkUpdate(direction="both", delay_s=0.0, jitter_s=0.0, loss=0.0, reorder=False)


@pytest.fixture(scope="module")
def deployment(
    credentials: Credentials,
) -> Iterator[tuple[str, str, ChildProcess]]:
    """(the controller's endpoint, the relay's endpoint, the relay process) for this module."""
    with (
        running_controller(ROBOT, TASK, credentials) as (controller, _process),
        running_relay(controller, credentials, "--report-every", "1") as (relay, process),
    ):
        yield controller, relay, process


@pytest.fixture
def operator(
    deployment: tuple[str, str, ChildProcess], credentials: Credentials
) -> Iterator[zenoh.Session]:
    """An operator's session through the relay; the relay's impairment is perfect again after."""
    session = open_session([], [deployment[1]], as_role(credentials, "operator"), client=True)
    try:
        yield session
    finally:
        ask_relay(session, PERFECT)
        session.close()


def _sequence(sample: zenoh.Sample) -> int:
    return int(struct.unpack_from("<Q", sample.payload.to_bytes(), 16)[0])


class _Arrivals:
    """When each state frame (by sequence) reached a session, on this process's clock."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.times: dict[int, float] = {}
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(key, self._on_frame)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        with self._lock:
            self.times[_sequence(sample)] = now

    def snapshot(self) -> dict[int, float]:
        with self._lock:
            return dict(self.times)

    def close(self) -> None:
        self._subscriber.undeclare()


def _record(
    deployment: tuple[str, str, ChildProcess],
    credentials: Credentials,
    seconds: float,
    key: str = keys.state(ROBOT),
) -> tuple[dict[int, float], dict[int, float]]:
    """The arrival times of the frames on `key` seen directly and through the relay, over
    `seconds` of wall time, for the frames the direct session saw (the relay's own in-flight
    frames at the end are left out: the last second is cut)."""
    observer = as_role(credentials, "observer")
    direct = open_session([], [deployment[0]], observer, client=True)
    relayed = open_session([], [deployment[1]], observer, client=True)
    first, second = _Arrivals(direct, key), _Arrivals(relayed, key)
    try:
        time.sleep(seconds)
        relayed_times = second.snapshot()
        direct_times = first.snapshot()
    finally:
        first.close()
        second.close()
        direct.close()
        relayed.close()
    # Frames sent in the first 0.5 s (both subscriptions being set up) and the last 1 s (still
    # in flight through the relay) are not compared.
    sequences = sorted(direct_times)
    start = sequences[0] + 500
    end = sequences[-1] - 1000
    window = {s: t for s, t in direct_times.items() if start <= s <= end}
    return window, relayed_times


def test_state_frames_arrive_with_the_configured_delay(
    deployment: tuple[str, str, ChildProcess], credentials: Credentials, operator: zenoh.Session
) -> None:
    reply = ask_relay(operator, NetworkUpdate(direction="downstream", delay_s=0.08, jitter_s=0.01))
    assert reply.ok, reply.detail
    direct, relayed = _record(deployment, credentials, 3.0)
    delays_ms = sorted(1e3 * (relayed[s] - t) for s, t in direct.items() if s in relayed)
    assert len(delays_ms) >= 0.9 * len(direct)
    median = delays_ms[len(delays_ms) // 2]
    # 80 ms ± 10 ms asked; the direct path and the relay's own forwarding add a little.
    assert 70.0 <= median <= 110.0, median
    status = ask_relay(operator).status
    assert status is not None
    # The report's window also holds the frames of before the change (no delay): its p99 is
    # of the new ones, about 80 + 2.3 · 10 ms.
    report = status.downstream.report
    assert report.delay_p99_ms is not None and 90.0 <= report.delay_p99_ms <= 120.0
    assert status.downstream.spec.delay_s == 0.08 and status.upstream.spec.delay_s == 0.0


def test_a_lossy_link_drops_about_the_configured_fraction_and_counts_it(
    deployment: tuple[str, str, ChildProcess], credentials: Credentials, operator: zenoh.Session
) -> None:
    before = _status(operator).downstream.report
    assert ask_relay(operator, NetworkUpdate(direction="downstream", loss=0.3)).ok
    direct, relayed = _record(deployment, credentials, 2.5)
    after = _status(operator).downstream.report
    seen = sum(1 for s in direct if s in relayed)
    lost = 1.0 - seen / len(direct)
    assert 0.25 <= lost <= 0.35, (lost, len(direct))
    # The relay's books: every message offered is delivered or dropped, and it dropped about
    # the same share of everything it forwarded over the same time.
    assert after.sent == after.delivered + after.dropped
    dropped = (after.dropped - before.dropped) / (after.sent - before.sent)
    assert 0.25 <= dropped <= 0.35, dropped


def test_a_wrench_session_opened_and_driven_through_the_relay_pushes_the_arm(
    deployment: tuple[str, str, ChildProcess], credentials: Credentials, operator: zenoh.Session
) -> None:
    assert ask_relay(operator, NetworkUpdate(delay_s=0.03, jitter_s=0.005, reorder=False)).ok
    perturber = as_role(credentials, "perturber")
    with RobotLink.connect(ROBOT, [deployment[1]], perturber) as link:
        limits = SessionLimits(max_force_N=30.0, max_torque_Nm=5.0, energy_budget_J=20.0)
        with link.open_perturbation(limits, "through the relay") as session:
            for _ in range(100):  # 0.5 s at 200 Hz
                session.send((10.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                time.sleep(0.005)
            inspected = session.status()
    assert inspected.messages >= 90  # none lost: the link is lossless, only delayed
    assert inspected.rejected == 0
    assert inspected.work_J > 0.0
    upstream = _status(operator).upstream.report
    assert upstream.delivered >= 100 and upstream.reordered == 0


def test_a_config_change_applies_live_to_queries_both_ways(
    operator: zenoh.Session,
) -> None:
    with Fleet(operator) as fleet:
        fleet.status(ROBOT)
        assert ask_relay(operator, NetworkUpdate(delay_s=0.15)).ok
        started = time.monotonic()
        assert fleet.status(ROBOT).robot == ROBOT
        # The query waits 150 ms on the way up and its reply 150 ms on the way down: never less.
        assert time.monotonic() - started >= 0.3
    status = _status(operator)
    assert status.upstream.spec.delay_s == status.downstream.spec.delay_s == 0.15


@pytest.mark.parametrize(
    ("body", "detail"),
    [
        ({"delay_s": -0.1}, "config: delay_s: input should be greater than or equal to 0"),
        ({"delay_s": 11}, "config: delay_s: input should be less than or equal to 10"),
        ({"loss": 1.5}, "config: loss: input should be less than or equal to 1"),
        ({"loss": "0.1"}, "config: loss: input should be a valid number"),
        ({"reorder": 1}, "config: reorder: input should be a valid boolean"),
        ({"direction": "sideways", "delay_s": 0.1}, "config: direction: input should be"),
        ({"delay_ms": 150}, "config: delay_ms: unknown field"),
        ({}, "config: (top level): expected at least one of delay_s, jitter_s, loss, reorder"),
        ([1, 2], "config: expected a JSON object, got list"),
    ],
)
def test_a_bad_config_is_refused_precisely_and_changes_nothing(
    operator: zenoh.Session, body: object, detail: str
) -> None:
    assert ask_relay(operator, NetworkUpdate(direction="upstream", delay_s=0.02)).ok
    before = _status(operator)
    reply = _raw_config(operator, json.dumps(body).encode())
    assert not reply["ok"]
    assert reply["detail"].lower().startswith(detail.lower()), reply["detail"]
    after = _status(operator)
    assert after.upstream.spec == before.upstream.spec
    assert after.downstream.spec == before.downstream.spec


def test_a_non_finite_value_is_refused_before_it_is_parsed(operator: zenoh.Session) -> None:
    reply = _raw_config(operator, b'{"delay_s": NaN}')
    assert not reply["ok"] and "non-finite number NaN at body.delay_s" in reply["detail"], reply[
        "detail"
    ]


def test_only_the_operator_may_change_the_impairment(
    deployment: tuple[str, str, ChildProcess], credentials: Credentials, operator: zenoh.Session
) -> None:
    for role in ("observer", "perturber"):
        session = open_session([], [deployment[1]], as_role(credentials, role), client=True)
        try:
            assert ask_relay(session).ok  # anyone may read the status
            with pytest.raises(RelayUnreachableError, match="operator"):
                ask_relay(session, NetworkUpdate(loss=1.0), timeout_s=1.0)
        finally:
            session.close()
    assert _status(operator).downstream.spec.loss == 0.0


def test_a_peer_with_a_wrong_password_is_refused_by_the_relay(
    deployment: tuple[str, str, ChildProcess],
) -> None:
    with pytest.raises(ConnectError):
        open_session([], [deployment[1]], ZenohCredentials("operator", "guessed"), client=True)


def test_fleet_discovery_works_through_the_relay(
    deployment: tuple[str, str, ChildProcess], credentials: Credentials
) -> None:
    with Fleet.connect([deployment[1]], as_role(credentials, "observer")) as fleet:
        deadline = time.monotonic() + 10.0
        while ROBOT not in fleet.alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert fleet.alive() == {ROBOT}
        assert fleet.active_task(ROBOT).robot == ROBOT
    assert ROBOT in _status_of(deployment, credentials).robots


_HOSTILE = settings(
    max_examples=150,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


def test_hostile_messages_on_the_relays_keys_do_not_crash_it(
    deployment: tuple[str, str, ChildProcess], operator: zenoh.Session
) -> None:
    json_values = st.recursive(
        st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=20),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
        max_leaves=12,
    )
    shaped = st.fixed_dictionaries(
        {},
        optional={
            "direction": st.text(max_size=12) | st.sampled_from(["both", "upstream"]),
            "delay_s": st.floats() | st.integers() | st.text(max_size=5),
            "jitter_s": st.floats(),
            "loss": st.floats() | st.booleans(),
            "reorder": json_values,
        },
    )
    payloads = st.one_of(
        st.binary(max_size=300),
        json_values.map(lambda v: json.dumps(v).encode()),
        shaped.map(lambda v: json.dumps(v).encode()),
        st.integers(1, 40).map(lambda n: b"[" * 1000 * n),
        st.just(b"{" + b'"delay_s": 0.0,' * 200 + b'"loss": 0}'),  # oversized
    )
    relay_keys = st.sampled_from([keys.RELAY_CONFIG, keys.RELAY_STATUS])

    @seed(20261216)
    @_HOSTILE
    @given(relay_keys, payloads)
    def answered(key: str, payload: bytes) -> None:
        replies = list(operator.get(key, payload=payload, timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
        answer = json.loads(replies[0].ok.payload.to_bytes())
        assert answer["ok"] or answer["detail"].startswith(key.rsplit("/", 1)[1] + ":")

    answered()
    # Puts and queries under forwarded keys that no controller could have made, and queries on
    # verbs that do not exist, are refused and counted.
    operator.put("pds/arm1/wrench/not a session", b"\x00" * 88)
    list(operator.get("pds/arm1/control/nonsense", timeout=2.0))
    status = _status(operator)
    spec = status.downstream.spec
    assert spec.delay_s <= 10.0 and 0.0 <= spec.loss <= 1.0
    assert status.rejects.get("bad_key", 0) >= 1
    assert sum(status.rejects.values()) >= 50
    assert deployment[2].poll() is None
    # The controller behind it still answers through it.
    with Fleet(operator) as fleet:
        assert fleet.status(ROBOT).robot == ROBOT


def test_the_relay_prints_its_report_and_a_final_one_when_stopped(
    credentials: Credentials,
) -> None:
    with (
        running_controller(ROBOT, TASK, credentials) as (controller, _process),
        running_relay(controller, credentials, "--delay-ms", "5", "--report-every", "0.5") as (
            _endpoint,
            relay,
        ),
    ):
        relay.wait_for_line("downstream: delay 5 ms")
        relay.stop()
    lines = relay.last_lines()
    assert any("pds relay: final report" in line for line in lines)
    document = "\n".join(lines[lines.index("{") :])
    final = RelayStatus.model_validate_json(document)
    assert final.downstream.report.sent >= 100  # frames of the half second it ran
    assert final.downstream.spec.delay_s == 0.005


def _status(session: zenoh.Session) -> RelayStatus:
    status = ask_relay(session).status
    assert status is not None
    return status


def _status_of(deployment: tuple[str, str, ChildProcess], credentials: Credentials) -> RelayStatus:
    session = open_session([], [deployment[1]], as_role(credentials, "observer"), client=True)
    try:
        return _status(session)
    finally:
        session.close()


def _raw_config(session: zenoh.Session, body: bytes) -> dict[str, object]:
    replies = list(session.get(keys.RELAY_CONFIG, payload=body, timeout=5.0))
    assert replies and replies[0].ok is not None
    answer: dict[str, object] = json.loads(replies[0].ok.payload.to_bytes())
    return answer


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--no-zenoh-auth", "--delay-ms", "20000"], "--delay-ms: expected 0 to 10000, got 20000"),
        (["--no-zenoh-auth", "--jitter-ms", "-1"], "--jitter-ms: expected 0 to 10000, got -1"),
        (["--no-zenoh-auth", "--loss", "1.5"], "--loss: expected 0 to 1, got 1.5"),
        (["--no-zenoh-auth", "--loss", "nan"], "--loss: expected 0 to 1, got nan"),
        (["--role", "perturber"], "--dictionary: a relay with credentials needs the deployment's"),
        (["--role", "operator", "--dictionary", "/nonexistent"], "/nonexistent does not exist"),
    ],
)
def test_bad_relay_flags_are_refused_with_the_flag_named(
    credentials: Credentials, flags: list[str], message: str
) -> None:
    if flags[0] == "--role":
        flags = ["--zenoh-credentials", str(credentials[flags[1]]), *flags[2:]]
    result = run_pds("relay", "--connect", "tcp/127.0.0.1:9", "--listen", "tcp/127.0.0.1:9", *flags)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr, result.stderr


def test_pds_up_refuses_a_bad_network_flag_with_the_flag_named() -> None:
    result = run_pds("up", "--network-loss", "2")
    assert result.returncode == 2
    assert "--network-loss: expected 0 to 1, got 2" in result.stderr, result.stderr


def test_a_teleoperation_session_works_through_the_relay_under_access_control(
    credentials: Credentials,
) -> None:
    from pds.clients.sdk.haptic_master import Step
    from pds.clients.sdk.teleop import run_teleop

    robot = "teleop1"
    with (
        running_controller(robot, None, credentials) as (controller, _process),
        running_relay(controller, credentials, "--delay-ms", "25") as (relay, _r),
        RobotLink.connect(robot, [relay], as_role(credentials, "perturber")) as link,
    ):
        report = run_teleop(
            link, Step(at_s=0.3, before=(0.0, 0.0, 0.0), after=(0.0, 0.05, 0.0)), 3.0
        )
        network = _status(link.session)
    # The robot's packets come back through the relay, 50 ms round trip, none refused.
    assert report.received > 0.5 * report.periods, report.summary()
    assert report.rejected == 0
    assert report.final_slave_m is not None and report.final_slave_m[1] > 0.025
    assert report.min_stored_energy_J >= -1e-9
    assert network.upstream.report.delivered > 0.5 * report.periods
    assert network.downstream.report.delivered > 0


def test_a_link_through_a_delayed_relay_waits_for_the_delay_before_it_gives_up(
    deployment: tuple[str, str, ChildProcess],
    credentials: Credentials,
    operator: zenoh.Session,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 29: `pds teleop` through a relay delaying 5 s each way gave up after its 10 s
    timeout while the controller did what it asked. A link now asks the relay on its path for
    its impairment and waits that much longer. Here the base timeout is cut to 0.3 s and the
    relay delays 0.4 s each way: the status query's 0.8 s round trip must still be waited for."""
    from pds.clients.sdk import robot_link

    assert ask_relay(operator, NetworkUpdate(direction="both", delay_s=0.4, jitter_s=0.01)).ok
    monkeypatch.setattr(robot_link, "QUERY_TIMEOUT_S", 0.3)
    observer = as_role(credentials, "observer")
    with RobotLink.connect(ROBOT, [deployment[1]], observer) as link:
        assert link.query_timeout_s == pytest.approx(0.3 + 0.8 + 0.06)
        started = time.monotonic()
        assert link.status().mode in ("running", "holding")
        assert time.monotonic() - started >= 0.7  # it did go through the delay
    with RobotLink.connect(ROBOT, [deployment[0]], observer) as direct:
        assert direct.query_timeout_s == 0.3  # no relay on the direct path
