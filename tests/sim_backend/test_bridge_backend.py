"""The controller's end of the bridge (sim_backend/bridge/controller_link.py) against a scripted
driver on loopback: it connects on a fresh hello (after its challenge), tells stale, missing,
out-of-order and foreign states apart, says why it must hold, clips what it sends to the
driver's limits, and no datagram makes it raise (fuzzed).

Authentication: a stranger (a plain socket without the key) is counted and changes nothing,
before the first hello and while the driver is stale; a forged, a replayed and a truncated
datagram are counted and dropped; only a fresh authenticated hello with other limits is a
fault; without a key on both sides it works, and a mismatch says so.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pds.protocol.bridge_wire import (
    BridgeEndpoint,
    Challenge,
    Command,
    DriverHello,
    DriverState,
    encode_hello,
    encode_state,
)
from pds.sim_backend.bridge.controller_link import (
    CHALLENGE_INTERVAL_S,
    STARTUP_STATES,
    BridgeBackend,
    parse_endpoint,
)
from pds.sim_backend.errors import BackendError, BackendInputError

DOF = 7
LIMITS = np.full(DOF, 40.0)
RATES = np.full(DOF, 1000.0)
HELLO = DriverHello(DOF, 5, 1000, LIMITS, RATES, "iiwa14")
Q = np.linspace(-0.5, 0.5, DOF)
KEY = b"bridge-test-key-" * 2
OTHER_KEY = b"another-test-key" * 2


def _state(sequence: int, **fields: object) -> DriverState:
    values: dict[str, object] = {
        "sequence": sequence,
        "driver_time_ns": sequence * 1_000_000,
        "applied_command": 0,
        "applied_command_time_ns": 0,
        "holding": False,
        "fault": 0,
        "q": Q + 1e-3 * sequence,
        "dq": np.zeros(DOF),
        "tau_measured": np.full(DOF, np.nan),
    }
    values.update(fields)
    return DriverState(**values)  # type: ignore[arg-type]


class ScriptedDriver:
    """A driver played by the test: it seals what it is told with its key (None: none), does
    the hello's handshake, and reads the commands."""

    def __init__(self, backend: BridgeBackend, key: bytes | None = KEY) -> None:
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.socket.settimeout(2.0)
        self.target = backend.address
        self.end = BridgeEndpoint("driver", key)
        self.controller_boot = 0

    def restart(self) -> None:
        """A new run of the driver, from the same address: a new boot, its sequence anew."""
        self.end = BridgeEndpoint("driver", self.end.key)
        self.controller_boot = 0

    def send(self, datagram: bytes) -> None:
        self.socket.sendto(datagram, self.target)

    def sealed(self, message: bytes) -> bytes:
        return self.end.seal(message, self.controller_boot)

    def hello(self, hello: DriverHello = HELLO) -> bytes:
        datagram = self.sealed(encode_hello(hello))
        self.send(datagram)
        return datagram

    def state(self, sequence: int, **fields: object) -> bytes:
        datagram = self.sealed(encode_state(_state(sequence, **fields)))
        self.send(datagram)
        return datagram

    def receive(self) -> object:
        return self.end.open(self.socket.recv(2048))

    def answer_challenge(self, hello: DriverHello = HELLO) -> None:
        """Read the controller's challenge, and say hello again echoing its boot."""
        datagram = self.receive()
        assert isinstance(datagram.message, Challenge)  # type: ignore[attr-defined]
        assert datagram.peer_boot == self.end.boot  # type: ignore[attr-defined]
        self.controller_boot = datagram.boot  # type: ignore[attr-defined]
        self.hello(hello)

    def command(self) -> Command:
        datagram = self.receive()
        message = datagram.message  # type: ignore[attr-defined]
        assert isinstance(message, Command)
        return message


def _stranger() -> socket.socket:
    """A plain UDP socket: whoever can reach the controller's port, without the key."""
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    stranger.settimeout(0.1)
    return stranger


def _impostor_datagrams(key: bytes | None) -> list[bytes]:
    """What a stranger sends: hellos with other limits and states, sealed with `key` (another
    key, or none), as fresh as it can make them."""
    end = BridgeEndpoint("driver", key)
    other = HELLO._replace(torque_limits=LIMITS * 10, torque_rate_limits=RATES * 10)
    return [
        end.seal(encode_hello(other), 0),
        end.seal(encode_state(_state(1000, q=np.zeros(DOF))), 0),
        end.seal(encode_hello(DriverHello(3, 5, 1000, np.ones(3), np.ones(3), "iiwa14")), 0),
    ]


@pytest.fixture
def backend() -> Iterator[BridgeBackend]:
    # No start-up grace: these tests time the stale limit from the first state.
    link = BridgeBackend(("127.0.0.1", 0), key=KEY, startup_states=0)
    yield link
    link.close()


def _connected(backend: BridgeBackend, key: bytes | None = KEY) -> ScriptedDriver:
    driver = ScriptedDriver(backend, key)
    with ThreadPoolExecutor(1) as pool:
        connecting = pool.submit(backend.connect, 2.0)
        driver.hello()
        driver.answer_challenge()
        driver.state(1)
        assert connecting.result().model == HELLO.model
    return driver


def _settle() -> None:
    time.sleep(0.01)  # loopback delivers in microseconds; this leaves margin on a busy machine


def test_it_connects_on_a_hello_and_takes_its_period_joints_and_model(
    backend: BridgeBackend,
) -> None:
    _connected(backend)
    assert (backend.dof, backend.period_s, backend.model_name) == (DOF, 1e-3, "iiwa14")
    assert not backend.simulated and backend.paces_itself and backend.kind == "bridge"
    np.testing.assert_array_equal(backend.read_state().q, Q + 1e-3)
    with pytest.raises(BackendInputError, match="cannot be placed"):
        backend.reset(Q)


def test_without_a_driver_connect_says_where_it_listened(backend: BridgeBackend) -> None:
    with pytest.raises(BackendError, match=r"no driver said hello on 127\.0\.0\.1:\d+ within"):
        backend.connect(timeout_s=0.05)


def test_missing_and_out_of_order_states_are_counted_and_never_used(
    backend: BridgeBackend,
) -> None:
    driver = _connected(backend)
    backend.read_state()
    driver.state(4)  # 2 and 3 missing
    _settle()
    assert backend.read_state().q[0] == pytest.approx(Q[0] + 4e-3)
    driver.state(3)  # late: overtaken by 4
    driver.state(5)
    _settle()
    assert backend.read_state().q[0] == pytest.approx(Q[0] + 5e-3)
    assert backend.counters["missing"] == 2 and backend.counters["out_of_order"] == 1


def test_a_controller_that_fell_behind_uses_the_newest_state(backend: BridgeBackend) -> None:
    driver = _connected(backend)
    backend.read_state()
    for sequence in (2, 3, 4):
        driver.state(sequence)
    _settle()
    assert backend.read_state().q[0] == pytest.approx(Q[0] + 4e-3)
    assert backend.counters["skipped"] == 2


def test_a_silent_driver_makes_stale_ticks_and_then_a_reason_to_hold(
    backend: BridgeBackend,
) -> None:
    _connected(backend)
    backend.read_state()
    assert backend.hold_reason() is None
    started = time.monotonic()
    while time.monotonic() - started < 0.02:
        state = backend.read_state()  # one period each, on the last state
    np.testing.assert_array_equal(state.q, Q + 1e-3)
    assert backend.counters["stale_ticks"] >= 5
    reason = backend.hold_reason()
    assert reason is not None and "no state from the driver for" in reason


def test_over_its_first_states_the_link_grants_a_start_up_grace() -> None:
    """`pds up --fake-robot` held at every start: both processes warming up let 5.5 ms pass
    between two states. Over the first `STARTUP_STATES` states the limit is 50 ms; then 5 ms."""
    link = BridgeBackend(("127.0.0.1", 0), key=KEY)
    try:
        driver = _connected(link)
        link.read_state()
        time.sleep(0.02)
        assert link.hold_reason() is None  # 20 ms of silence, inside the grace
        time.sleep(0.04)
        reason = link.hold_reason()
        assert reason is not None and "(limit 50 ms)" in reason
        for sequence in range(2, STARTUP_STATES + 2):
            driver.state(sequence)
            link.read_state()
        assert link.counters["states"] >= STARTUP_STATES
        time.sleep(0.02)
        reason = link.hold_reason()
        assert reason is not None and "(limit 5 ms)" in reason  # the grace is over
    finally:
        link.close()


@pytest.mark.parametrize(
    ("fields", "expected"),
    [
        ({"fault": 1, "holding": True}, "a fault: power_cut (code 1)"),
        ({"fault": 2, "holding": True}, "a fault: reflex (code 2)"),
        ({"holding": True, "applied_command": 7}, "its watchdog fired"),
    ],
)
def test_the_drivers_flags_are_reasons_to_hold(
    backend: BridgeBackend, fields: dict[str, object], expected: str
) -> None:
    driver = _connected(backend)
    driver.state(2, **fields)
    _settle()
    backend.read_state()
    reason = backend.hold_reason()
    assert reason is not None and expected in reason


def test_a_driver_holding_before_it_took_a_command_is_no_reason(backend: BridgeBackend) -> None:
    driver = _connected(backend)
    driver.state(2, holding=True)
    _settle()
    backend.read_state()
    assert backend.hold_reason() is None


def _restart(backend: BridgeBackend, driver: ScriptedDriver) -> None:
    """The driver's new run says hello; the controller challenges it; it says it again."""
    time.sleep(CHALLENGE_INTERVAL_S)  # a challenge since the connection's is not spaced yet
    driver.restart()
    driver.hello()
    backend.read_state()
    driver.answer_challenge()


def test_a_restarted_driver_is_picked_up_and_held_for(backend: BridgeBackend) -> None:
    driver = _connected(backend)
    driver.state(50)
    _settle()
    backend.read_state()
    _restart(backend, driver)
    driver.state(1)  # its sequence starts again
    _settle()
    assert backend.read_state().q[0] == pytest.approx(Q[0] + 1e-3)
    assert backend.counters["restarts"] == 1 and backend.counters["out_of_order"] == 0
    reason = backend.hold_reason()
    assert reason is not None and "restarted" in reason


def test_a_restarted_driver_from_another_port_is_taken_once_the_old_one_is_stale(
    backend: BridgeBackend,
) -> None:
    old = _connected(backend)
    backend.read_state()
    time.sleep(0.01)  # past the 5 ms stale limit: the old run is gone
    new = ScriptedDriver(backend)
    new.hello()
    backend.read_state()
    new.answer_challenge()
    new.state(1)
    _settle()
    backend.read_state()
    assert backend.counters["restarts"] == 1
    backend.write_torques(np.zeros(DOF))
    assert new.command().state_sequence == 1
    old.state(2)  # the old run's boot is left behind
    _settle()
    backend.read_state()
    assert backend.counters["rejected_other_driver"] == 1


def test_a_fresh_authenticated_hello_with_other_limits_is_a_fault(
    backend: BridgeBackend,
) -> None:
    driver = _connected(backend)
    driver.hello(HELLO._replace(torque_limits=LIMITS * 2))
    _settle()
    with pytest.raises(BackendError, match="other joints, period or limits"):
        backend.read_state()


def test_a_restarted_driver_with_other_limits_is_a_fault(backend: BridgeBackend) -> None:
    driver = _connected(backend)
    time.sleep(CHALLENGE_INTERVAL_S)
    driver.restart()
    driver.hello()
    backend.read_state()
    with pytest.raises(BackendError, match="other joints, period or limits"):
        driver.answer_challenge(HELLO._replace(period_us=2000))
        _settle()
        backend.read_state()


def test_a_hello_that_is_not_fresh_is_only_challenged(backend: BridgeBackend) -> None:
    """Another run's hello (a replay, or a driver that has not heard this controller): it is
    answered with a challenge, which carries nothing, and changes nothing."""
    driver = _connected(backend)
    time.sleep(CHALLENGE_INTERVAL_S)
    other_run = BridgeEndpoint("driver", KEY)
    driver.send(other_run.seal(encode_hello(HELLO._replace(torque_limits=LIMITS * 2)), 0))
    driver.state(2)
    _settle()
    assert backend.read_state().q[0] == pytest.approx(Q[0] + 2e-3)
    challenge = driver.receive()
    assert isinstance(challenge.message, Challenge)  # type: ignore[attr-defined]
    assert challenge.peer_boot == other_run.boot  # type: ignore[attr-defined]
    assert backend.counters["restarts"] == 0 and backend.hold_reason() is None


def test_a_stranger_before_the_first_hello_changes_nothing_and_hears_nothing(
    backend: BridgeBackend,
) -> None:
    with _stranger() as stranger:
        for datagram in _impostor_datagrams(OTHER_KEY) + _impostor_datagrams(None):
            stranger.sendto(datagram, backend.address)
        stranger.sendto(b"PDSB", backend.address)
        _settle()
        driver = _connected(backend)
        backend.read_state()
        backend.write_torques(np.zeros(DOF))
        assert driver.command().state_sequence == 1
        with pytest.raises(TimeoutError):
            stranger.recv(2048)
    counters = backend.counters
    assert counters["rejected_bad_tag"] == 3 and counters["rejected_peer_without_auth"] == 3
    assert counters["rejected_truncated"] == 1 and counters["challenges"] == 1
    np.testing.assert_array_equal(backend.hello.torque_limits, LIMITS)  # type: ignore[union-attr]


def test_a_stranger_while_the_driver_is_stale_changes_nothing_and_hears_nothing(
    backend: BridgeBackend,
) -> None:
    driver = _connected(backend)
    backend.read_state()
    time.sleep(0.02)  # the driver stalls past the stale limit
    assert "no state from the driver" in (backend.hold_reason() or "")
    with _stranger() as stranger:
        for datagram in _impostor_datagrams(OTHER_KEY) * 3:
            stranger.sendto(datagram, backend.address)
        _settle()
        backend.read_state()  # no fault: the stranger's other limits are not authenticated
        driver.state(2)  # the driver resumes
        _settle()
        assert backend.read_state().q[0] == pytest.approx(Q[0] + 2e-3)
        assert backend.hold_reason() is None
        backend.write_torques(np.zeros(DOF))
        assert driver.command().state_sequence == 2
        with pytest.raises(TimeoutError):
            stranger.recv(2048)
    assert backend.counters["rejected_bad_tag"] == 9 and backend.counters["restarts"] == 0


def test_a_forged_a_replayed_and_a_truncated_datagram_are_counted_and_dropped(
    backend: BridgeBackend,
) -> None:
    driver = _connected(backend)
    backend.read_state()
    captured = driver.state(2)
    _settle()
    assert backend.read_state().q[0] == pytest.approx(Q[0] + 2e-3)
    stale_ticks = backend.counters["stale_ticks"]
    forged = bytearray(driver.sealed(encode_state(_state(3, q=np.zeros(DOF)))))
    forged[48] ^= 0x40  # q[0] changed after sealing
    driver.send(bytes(forged))
    driver.send(captured)  # replayed: its sequence is not newer
    driver.send(driver.sealed(encode_state(_state(4)))[:-1])
    driver.send(BridgeEndpoint("driver", OTHER_KEY).seal(encode_state(_state(5)), 0))
    _settle()
    state = backend.read_state()
    assert state.q[0] == pytest.approx(Q[0] + 2e-3)  # none of them used: a stale tick
    counters = backend.counters
    assert counters["rejected_bad_tag"] == 2 and counters["rejected_old_sequence"] == 1
    assert counters["rejected_truncated"] == 1 and counters["stale_ticks"] == stale_ticks + 1
    driver.state(6)
    _settle()
    assert backend.read_state().q[0] == pytest.approx(Q[0] + 6e-3)


def test_a_replayed_hello_of_the_drivers_run_draws_nothing(backend: BridgeBackend) -> None:
    """Its first hello (not fresh when it was sent) replayed: older than what was taken from
    that run, so not even a challenge."""
    driver = ScriptedDriver(backend)
    with ThreadPoolExecutor(1) as pool:
        connecting = pool.submit(backend.connect, 2.0)
        first = driver.hello()
        driver.answer_challenge()
        driver.state(1)
        connecting.result()
    time.sleep(CHALLENGE_INTERVAL_S)
    driver.send(first)
    _settle()
    backend.read_state()
    assert backend.counters["rejected_old_sequence"] == 1 and backend.counters["challenges"] == 1
    driver.socket.settimeout(0.05)
    with pytest.raises(TimeoutError):
        driver.receive()


def test_a_replayed_hello_of_a_run_left_behind_changes_nothing(backend: BridgeBackend) -> None:
    driver = _connected(backend)
    first_run_hello = driver.sealed(encode_hello(HELLO))  # fresh, never sent: as if captured
    backend.read_state()
    _restart(backend, driver)
    driver.state(1)
    _settle()
    backend.read_state()
    driver.send(first_run_hello)
    driver.state(2)
    _settle()
    assert backend.read_state().q[0] == pytest.approx(Q[0] + 2e-3)
    assert backend.counters["rejected_retired_boot"] == 1 and backend.counters["restarts"] == 1


def test_a_second_driver_with_the_key_does_not_take_over_a_live_one() -> None:
    backend = BridgeBackend(("127.0.0.1", 0), key=KEY, stale_after_s=1.0)  # ours stays live
    try:
        driver = _connected(backend)
        backend.read_state()
        time.sleep(CHALLENGE_INTERVAL_S)
        second = ScriptedDriver(backend)
        second.hello()
        driver.state(2)
        _settle()
        backend.read_state()
        second.answer_challenge()
        second.state(99, q=np.zeros(DOF))
        driver.state(3)
        _settle()
        assert backend.read_state().q[0] == pytest.approx(Q[0] + 3e-3)
        assert backend.counters["rejected_second_driver"] == 1
        assert backend.counters["rejected_other_driver"] == 1
        assert backend.counters["restarts"] == 0
    finally:
        backend.close()


def test_without_a_key_on_both_sides_it_connects_and_a_changed_hello_is_no_fault() -> None:
    """--no-bridge-auth: no hello can be authenticated, so none may fault the controller."""
    backend = BridgeBackend(("127.0.0.1", 0), key=None)
    try:
        driver = _connected(backend, key=None)
        assert not backend.authenticated
        backend.read_state()
        driver.hello(HELLO._replace(torque_limits=LIMITS * 2))
        driver.state(2)
        _settle()
        assert backend.read_state().q[0] == pytest.approx(Q[0] + 2e-3)
        assert backend.counters["rejected_changed_robot"] == 1
    finally:
        backend.close()


@pytest.mark.parametrize(
    ("controller_key", "driver_key", "expected"),
    [
        (KEY, None, "no tag: the driver runs with --no-bridge-auth"),
        (None, KEY, "tagged: the driver has a bridge key, this controller runs with"),
        (KEY, OTHER_KEY, "their tag is wrong: the driver has another key"),
    ],
)
def test_sides_that_do_not_agree_on_the_key_get_a_clear_error(
    controller_key: bytes | None, driver_key: bytes | None, expected: str
) -> None:
    backend = BridgeBackend(("127.0.0.1", 0), key=controller_key)
    said: list[str] = []
    try:
        driver = ScriptedDriver(backend, driver_key)
        for _ in range(3):
            driver.hello()
            driver.state(1)
        with pytest.raises(BackendError, match="no driver said hello") as refused:
            backend.connect(timeout_s=0.2, say=said.append)
        assert expected in str(refused.value) and "6 datagrams refused" in str(refused.value)
        assert len(said) == 1 and expected in said[0]
        with pytest.raises(TimeoutError):
            driver.socket.settimeout(0.05)
            driver.socket.recv(2048)  # not even a challenge
    finally:
        backend.close()


def test_what_it_sends_keeps_to_the_drivers_torque_and_rate_limits(
    backend: BridgeBackend,
) -> None:
    driver = _connected(backend)
    backend.read_state()
    backend.write_torques(np.full(DOF, 10.0))
    first = driver.command()
    np.testing.assert_array_equal(first.torque, np.full(DOF, 10.0))
    assert first.state_sequence == 1 and not first.hold
    backend.write_torques(np.full(DOF, 500.0))  # beyond the limit, and a jump
    second = driver.command()
    np.testing.assert_array_equal(second.torque, np.full(DOF, 11.0))  # 1 N·m per period
    assert second.sequence == first.sequence + 1
    assert backend.counters["clipped_torque"] == 1 and backend.counters["clipped_rate"] == 1
    with pytest.raises(BackendInputError):
        backend.write_torques(np.full(DOF, np.nan))


def test_parse_endpoint() -> None:
    assert parse_endpoint("127.0.0.1:7600") == ("127.0.0.1", 7600)
    for text in ("127.0.0.1", ":7600", "host:port", "h:70000"):
        with pytest.raises(ValueError, match="HOST:PORT"):
            parse_endpoint(text)


@pytest.fixture
def connected() -> Iterator[tuple[BridgeBackend, ScriptedDriver]]:
    link = BridgeBackend(("127.0.0.1", 0), key=KEY)
    driver = _connected(link)
    yield link, driver
    link.close()


def _accounted(backend: BridgeBackend) -> int:
    """Datagrams used or refused so far (hellos apart)."""
    counters = backend.counters
    refused = sum(count for name, count in counters.items() if name.startswith("rejected_"))
    return counters["states"] + counters["out_of_order"] + refused


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    noise=st.lists(st.binary(max_size=400), max_size=6),
    flip=st.tuples(st.integers(0, 10_000), st.integers(1, 255)),
)
def test_every_datagram_is_used_or_counted_and_none_makes_it_raise(
    connected: tuple[BridgeBackend, ScriptedDriver], noise: list[bytes], flip: tuple[int, int]
) -> None:
    backend, driver = connected
    backend.read_state()
    before = _accounted(backend)
    valid = bytearray(driver.sealed(encode_state(_state(3))))
    offset, mask = flip
    valid[offset % len(valid)] ^= mask  # any byte, the trailer's too
    datagrams = [datagram for datagram in noise if datagram] + [bytes(valid)]
    for datagram in datagrams:
        driver.send(datagram)
    _settle()
    state = backend.read_state()
    assert _accounted(backend) - before == len(datagrams)
    assert backend.counters["states"] == 1  # none of them was taken
    assert np.isfinite(state.q).all() and np.isfinite(state.dq).all()
