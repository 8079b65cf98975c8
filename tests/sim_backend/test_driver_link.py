"""The driver's end of the bridge (sim_backend/bridge/driver_link.py) against a scripted
controller socket on loopback: hellos until answered, a controller followed from its challenge,
commands taken only from it, only if they open with the key, are newer and echo this run, and
the faults it makes on purpose (a stall, a delay)."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pds.protocol.bridge_wire import (
    BridgeDatagram,
    BridgeEndpoint,
    Command,
    DriverHello,
    DriverState,
    encode_challenge,
    encode_command,
)
from pds.protocol.link_impairment import ImpairmentSpec
from pds.sim_backend.bridge.driver_link import HELLO_INTERVAL_S, DriverLink, LinkFaults

DOF = 7
HELLO = DriverHello(DOF, 5, 1000, np.full(DOF, 40.0), np.full(DOF, 1000.0), "iiwa14")
STATE = DriverState(1, 0, 0, 0, False, 0, np.zeros(DOF), np.zeros(DOF), np.zeros(DOF))
KEY = b"driver-link-test" * 2


class ScriptedController:
    """The controller played by the test: it seals with its key (None: none) and remembers the
    driver boot it last heard."""

    def __init__(self, key: bytes | None = KEY) -> None:
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.socket.settimeout(0.5)
        self.address = self.socket.getsockname()
        self.end = BridgeEndpoint("controller", key)
        self.driver_boot = 0

    def received(self) -> list[BridgeDatagram]:
        datagrams = []
        self.socket.settimeout(0.05)
        try:
            while True:
                datagrams.append(self.end.open(self.socket.recv(2048)))
                self.driver_boot = datagrams[-1].boot
        except TimeoutError:
            return datagrams

    def restart(self) -> None:
        """A new run of the controller on the same address: a new boot."""
        self.end = BridgeEndpoint("controller", self.end.key)

    def command_datagram(self, sequence: int) -> bytes:
        command = Command(sequence, 1, sequence, False, np.ones(DOF))
        return self.end.seal(encode_command(command), self.driver_boot)

    def command(self, to: tuple[str, int], sequence: int) -> bytes:
        datagram = self.command_datagram(sequence)
        self.socket.sendto(datagram, to)
        return datagram

    def challenge(self, to: tuple[str, int]) -> bytes:
        datagram = self.end.seal(encode_challenge(), self.driver_boot)
        self.socket.sendto(datagram, to)
        return datagram


@pytest.fixture
def controller() -> Iterator[ScriptedController]:
    scripted = ScriptedController()
    yield scripted
    scripted.socket.close()


class Followed:
    """How often the link told its driver of a new controller."""

    def __init__(self) -> None:
        self.count = 0

    def __call__(self) -> None:
        self.count += 1


def _link(
    controller: ScriptedController,
    faults: LinkFaults | None = None,
    key: bytes | None = KEY,
    followed: Followed | None = None,
) -> DriverLink:
    return DriverLink(
        controller.address,
        HELLO,
        key=key,
        faults=faults,
        on_new_controller=followed or Followed(),
    )


def _any(_command: Command) -> bool:
    return True


def _none(_command: Command) -> bool:
    return False


def _take(link: DriverLink, delay_s: float = 0.0) -> list[Command]:
    """What comes within 30 ms (and the link's one-way `delay_s`)."""
    time.sleep(0.01)
    return link.receive(time.monotonic() + delay_s + 0.02, _none)


def _followed(controller: ScriptedController, link: DriverLink, delay_s: float = 0.0) -> None:
    """The handshake: the driver's hello, the controller's challenge, the fresh hello (through
    a link that delays each way by `delay_s`)."""
    link.say_hello(time.monotonic(), unanswered=True)
    _take(link, delay_s)  # what it sends is released meanwhile
    (hello,) = controller.received()
    assert hello.peer_boot == 0
    controller.challenge(link.address)
    assert _take(link, delay_s) == []
    link.say_hello(time.monotonic(), unanswered=False)  # due at once
    _take(link, delay_s)
    (fresh,) = controller.received()
    assert isinstance(fresh.message, DriverHello) and fresh.peer_boot == controller.end.boot


def test_it_says_hello_at_once_and_again_while_unanswered(
    controller: ScriptedController,
) -> None:
    link = _link(controller)
    now = time.monotonic()
    link.say_hello(now, unanswered=True)
    link.say_hello(now + HELLO_INTERVAL_S / 2, unanswered=True)  # too soon
    link.say_hello(now + 1.01 * HELLO_INTERVAL_S, unanswered=True)
    link.say_hello(now + 3 * HELLO_INTERVAL_S, unanswered=False)  # answered: no more
    hellos = controller.received()
    assert len(hellos) == 2 and all(isinstance(d.message, DriverHello) for d in hellos)
    assert [d.sequence for d in hellos] == [1, 2] and all(d.peer_boot == 0 for d in hellos)
    link.close()


def test_a_challenge_makes_it_follow_the_controller_and_say_hello_again_at_once(
    controller: ScriptedController,
) -> None:
    followed = Followed()
    link = _link(controller, followed=followed)
    _followed(controller, link)
    assert followed.count == 1 and link.controllers == 1
    link.send_state(STATE, time.monotonic())
    (state,) = controller.received()
    assert state.peer_boot == controller.end.boot  # every datagram echoes it from now on
    link.close()


def test_commands_come_from_the_followed_controller_only_and_must_open(
    controller: ScriptedController,
) -> None:
    link = _link(controller)
    controller.received()
    controller.command(link.address, 1)  # before any challenge: not followed yet
    _followed(controller, link)
    controller.command(link.address, 2)
    controller.socket.sendto(b"PDSB garbage", link.address)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.sendto(controller.command_datagram(9), link.address)  # even if it is valid
    assert [c.sequence for c in _take(link)] == [2]
    assert link.dropped["stranger"] == 1 and link.dropped["other_controller"] == 1
    assert sum(link.dropped.values()) == 3
    link.close()


def test_a_forged_a_replayed_and_a_truncated_command_are_counted_and_dropped(
    controller: ScriptedController,
) -> None:
    link = _link(controller)
    _followed(controller, link)
    captured = controller.command(link.address, 1)
    assert [c.sequence for c in _take(link)] == [1]
    forged = bytearray(controller.command_datagram(2))
    forged[40] ^= 0x40  # the torque changed after sealing
    controller.socket.sendto(bytes(forged), link.address)
    controller.socket.sendto(captured, link.address)  # replayed
    controller.socket.sendto(controller.command_datagram(3)[:-1], link.address)
    other = BridgeEndpoint("controller", b"another-test-key" * 2)
    command = Command(4, 1, 4, False, np.full(DOF, 80.0))
    controller.socket.sendto(
        other.seal(encode_command(command), controller.driver_boot), link.address
    )
    assert _take(link) == []
    assert link.dropped["bad_tag"] == 2 and link.dropped["old_sequence"] == 1
    assert link.dropped["truncated"] == 1
    controller.command(link.address, 5)
    assert [c.sequence for c in _take(link)] == [5]
    link.close()


def test_a_restarted_controller_is_followed_and_the_old_one_never_again(
    controller: ScriptedController,
) -> None:
    followed = Followed()
    link = _link(controller, followed=followed)
    _followed(controller, link)
    old_challenge = controller.challenge(link.address)
    old_command = controller.command_datagram(41)
    controller.command(link.address, 40)
    assert [c.sequence for c in _take(link)] == [40]
    controller.restart()
    link.send_state(STATE, time.monotonic())
    controller.received()
    controller.challenge(link.address)
    controller.command(link.address, 1)  # its sequence starts again
    assert [c.sequence for c in _take(link)] == [1]
    assert followed.count == 2
    controller.socket.sendto(old_command, link.address)
    controller.socket.sendto(old_challenge, link.address)  # a replay of the old run's
    assert _take(link) == []
    assert link.dropped["other_controller"] == 1 and link.dropped["retired_controller"] == 1
    assert followed.count == 2
    link.close()


def test_a_challenge_or_a_command_for_another_run_of_the_driver_is_dropped(
    controller: ScriptedController,
) -> None:
    link = _link(controller)
    controller.driver_boot = 12345  # the driver's previous run
    controller.challenge(link.address)
    assert _take(link) == [] and link.dropped["stale_challenge"] == 1 and link.controllers == 0
    _followed(controller, link)
    controller.driver_boot = 12345
    controller.command(link.address, 2)
    assert _take(link) == [] and link.dropped["stale_echo"] == 1
    link.close()


@pytest.mark.parametrize(
    ("driver_key", "controller_key", "reason"),
    [(KEY, None, "peer_without_auth"), (None, KEY, "peer_with_auth")],
)
def test_sides_that_do_not_agree_on_the_key_drop_each_others_datagrams(
    driver_key: bytes | None, controller_key: bytes | None, reason: str
) -> None:
    controller = ScriptedController(controller_key)
    link = _link(controller, key=driver_key)
    try:
        controller.challenge(link.address)
        controller.command(link.address, 1)
        assert _take(link) == [] and link.dropped[reason] == 2 and link.controllers == 0
    finally:
        link.close()
        controller.socket.close()


def test_without_a_key_on_both_sides_it_follows_and_takes_commands() -> None:
    controller = ScriptedController(None)
    link = _link(controller, key=None)
    try:
        _followed(controller, link)
        controller.command(link.address, 1)
        assert [c.sequence for c in _take(link)] == [1] and not link.authenticated
    finally:
        link.close()
        controller.socket.close()


def test_a_stall_swallows_both_ways(controller: ScriptedController) -> None:
    link = _link(controller, LinkFaults(stall_at_s=0.0, stall_s=10.0))
    link.send_state(STATE, time.monotonic())
    controller.command(link.address, 1)
    time.sleep(0.01)
    assert link.receive(time.monotonic() + 0.02, _any) == []
    assert controller.received() == []
    assert link.stalled == 2
    link.close()


def test_a_delay_holds_commands_back(controller: ScriptedController) -> None:
    link = _link(controller, LinkFaults(ImpairmentSpec(delay_s=0.03)))
    _followed(controller, link, delay_s=0.03)
    controller.command(link.address, 1)
    time.sleep(0.005)
    started = time.monotonic()
    assert link.receive(started + 0.005, _any) == []  # still in flight
    (command,) = link.receive(started + 0.2, _any)
    assert command.sequence == 1 and time.monotonic() - started >= 0.02
    link.close()


@pytest.fixture
def followed_link(controller: ScriptedController) -> Iterator[DriverLink]:
    link = _link(controller)
    _followed(controller, link)
    yield link
    link.close()


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    noise=st.lists(st.binary(min_size=1, max_size=300), min_size=1, max_size=5),
    flip=st.tuples(st.integers(0, 10_000), st.integers(1, 255)),
)
def test_no_datagram_from_the_controller_makes_it_raise_or_is_taken_unless_sealed(
    controller: ScriptedController,
    followed_link: DriverLink,
    noise: list[bytes],
    flip: tuple[int, int],
) -> None:
    link = followed_link
    before = sum(link.dropped.values())
    valid = bytearray(controller.command_datagram(1))
    offset, mask = flip
    valid[offset % len(valid)] ^= mask
    for datagram in [*noise, bytes(valid)]:
        controller.socket.sendto(datagram, link.address)
    time.sleep(0.002)
    assert link.receive(time.monotonic() + 0.005, _none) == []
    assert sum(link.dropped.values()) - before == len(noise) + 1
