"""The bridge's authentication (docs/bridge.md), between real processes on loopback: `pds
controller --backend bridge`, `pds fake-robot`, and the test playing either end on a socket of
its own.

A stranger's hellos and states, before the driver's first hello and while the driver is stalled
past the stale limit, are counted and change nothing (the stranger hears nothing, the controller
neither faults nor exits, the driver drives on after a resume); forged, replayed and truncated
datagrams are counted and dropped by the controller and by the driver; a fresh authenticated
hello with other limits is a fault; --no-bridge-auth on both sides works, and a mismatch is a
clear error. The commands refuse to start without a key or --no-bridge-auth.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pds.clients.deploy.launcher import ChildProcess, free_port, free_udp_port, launch, pds_command
from pds.protocol.bridge_key import load_bridge_key, write_bridge_key
from pds.protocol.bridge_wire import (
    BridgeDatagram,
    BridgeEndpoint,
    Challenge,
    Command,
    DriverHello,
    DriverState,
    encode_challenge,
    encode_command,
    encode_hello,
    encode_state,
)
from tests.service.bridged import RELAXED_MS, ROBOT, bridged, frames_until, problem, until

DOF = 7
HELLO = DriverHello(DOF, 5, 1000, np.full(DOF, 176.0), np.full(DOF, 1000.0), "iiwa14")
IMPOSTOR_HELLO = HELLO._replace(torque_limits=np.full(DOF, 1000.0), period_us=500)
HOME_Q = np.array([0.0, 0.5, 0.0, -1.2, 0.0, 1.0, 0.0])
WRONG_KEY = b"not the bridge's key, a guess..."


def _state(sequence: int, q: np.ndarray = HOME_Q) -> DriverState:
    return DriverState(
        sequence, sequence * 1_000_000, 0, 0, False, 0, q, np.zeros(DOF), np.full(DOF, np.nan)
    )


def _impostor(stranger: socket.socket, controller: tuple[str, int]) -> dict[str, int]:
    """What a stranger without the key can send: hellos with other limits and states, sealed
    with a guessed key, with none, and in the bridge's first version; the rejects expected."""
    guessed = BridgeEndpoint("driver", WRONG_KEY)
    untagged = BridgeEndpoint("driver", None)
    version_1 = bytearray(encode_state(_state(1)))
    version_1[4] = 1
    for _ in range(5):
        for end in (guessed, untagged):
            stranger.sendto(end.seal(encode_hello(IMPOSTOR_HELLO), 0), controller)
            stranger.sendto(end.seal(encode_state(_state(10**6, q=np.zeros(DOF))), 0), controller)
        stranger.sendto(bytes(version_1), controller)
    return {"rejected_bad_tag": 10, "rejected_peer_without_auth": 10, "rejected_version": 5}


def test_a_stranger_before_the_first_hello_and_during_a_stall_changes_nothing(
    tmp_path: Path,
) -> None:
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    controllers: list[tuple[str, int]] = []
    expected: list[dict[str, int]] = []

    def before_the_driver(controller: tuple[str, int]) -> None:
        controllers.append(controller)
        expected.append(_impostor(stranger, controller))

    stall = ("--stall-at-s", "3.0", "--stall-ms", "1500")
    with (
        stranger,
        bridged(
            tmp_path,
            *stall,
            before_driver=before_the_driver,
            watchdog_ms=RELAXED_MS,
            stale_ms=RELAXED_MS,
        ) as run,
    ):
        frames_until(run.link, 1.0)  # the real driver drives
        assert run.link.status().mode == "running"
        # The stall: no state from the driver for longer than the stale limit.
        until(lambda: "no state from the driver" in (problem(run.link) or ""), "stall", 15.0)
        expected.append(_impostor(stranger, controllers[0]))
        time.sleep(0.1)
        still_stalled = "no state from the driver" in (problem(run.link) or "")
        assert run.controller.poll() is None  # neither a fault nor an exit
        until(lambda: problem(run.link) is None, "the driver back", 15.0)
        resume = run.link.resume()
        frames = frames_until(run.link, run.link.status().time_s + 1.5)
        final = run.link.status()
        stranger.settimeout(0.2)
        with pytest.raises(TimeoutError):
            stranger.recv(2048)  # no command, not even a challenge
        driver = run.driver_report()
    assert still_stalled, "the stranger's second burst did not fall in the stall"
    assert resume.ok, resume.detail
    assert final.mode == "running" and final.passive, (final.hold_reason, final.verdict_reasons)
    assert all(frame.mode == "running" for frame in frames[-100:])
    assert final.backend is not None
    counters = final.backend.link
    for reason, count in expected[0].items():
        assert counters.get(reason) == count + expected[1][reason], counters
    assert counters.get("restarts", 0) == 0 and counters.get("rejected_changed_robot", 0) == 0
    assert driver["link"]["stalled"] > 0 and driver["commands_taken"] > 4000


class ScriptedPeer:
    """One end of the bridge played by the test on a socket of its own, with the key."""

    def __init__(self, role: str, key: bytes | None) -> None:
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.socket.settimeout(5.0)
        self.end = BridgeEndpoint("driver" if role == "driver" else "controller", key)
        self.peer_boot = 0

    @property
    def address(self) -> tuple[str, int]:
        host, port = self.socket.getsockname()[:2]
        return str(host), int(port)

    def sealed(self, message: bytes) -> bytes:
        return self.end.seal(message, self.peer_boot)

    def receive(self) -> tuple[BridgeDatagram, tuple[str, int]]:
        raw, sender = self.socket.recvfrom(2048)
        return self.end.open(raw), (str(sender[0]), int(sender[1]))


@contextlib.contextmanager
def _fake_robot(folder: Path, controller: tuple[str, int], *auth: str) -> Iterator[ChildProcess]:
    driver = launch(
        "pds fake-robot",
        pds_command(
            "fake-robot",
            "--controller",
            f"{controller[0]}:{controller[1]}",
            "--watchdog-ms",
            str(RELAXED_MS),
            "--report",
            str(folder / "driver.json"),
            *auth,
        ),
    )
    try:
        driver.wait_for_line("states to")
        yield driver
    finally:
        driver.stop()


def test_the_driver_drops_forged_replayed_and_truncated_commands(tmp_path: Path) -> None:
    """A real `pds fake-robot` and the test as its controller: only sealed, fresh commands of
    the controller it follows are taken."""
    key_file = write_bridge_key(tmp_path / "bridge.key")
    controller = ScriptedPeer("controller", load_bridge_key(key_file))
    valid = 0
    with (
        controller.socket,
        _fake_robot(tmp_path, controller.address, "--bridge-key", str(key_file)) as driver,
    ):
        hello, address = controller.receive()
        assert isinstance(hello.message, DriverHello) and hello.peer_boot == 0
        controller.peer_boot = hello.boot
        controller.socket.sendto(controller.sealed(encode_challenge()), address)
        captured = b""
        while valid < 300:
            datagram, _ = controller.receive()
            if not isinstance(datagram.message, DriverState):
                continue
            if datagram.peer_boot != controller.end.boot:
                assert valid == 0  # sent before our challenge came; after it, it follows us
                continue
            valid += 1
            command = Command(
                valid, time.monotonic_ns(), datagram.message.sequence, True, np.zeros(DOF)
            )
            sealed = controller.sealed(encode_command(command))
            controller.socket.sendto(sealed, address)
            if valid == 100:
                captured = sealed
            if valid == 200:
                forged = bytearray(
                    controller.sealed(
                        encode_command(
                            command._replace(sequence=10**6, hold=False, torque=np.full(DOF, 80.0))
                        )
                    )
                )
                forged[40] ^= 0x01
                guessed = BridgeEndpoint("controller", WRONG_KEY).seal(
                    encode_command(command._replace(sequence=10**6)), hello.boot
                )
                for bad in (
                    bytes(forged),
                    captured,
                    controller.sealed(encode_command(command))[:-1],
                    guessed,
                ):
                    controller.socket.sendto(bad, address)
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
                    stranger.sendto(
                        controller.sealed(encode_command(command._replace(sequence=10**6))), address
                    )
        time.sleep(0.05)
        assert driver.poll() is None
    report = json.loads((tmp_path / "driver.json").read_text())
    assert report["link"]["dropped"] == {
        "bad_tag": 2,
        "old_sequence": 1,
        "truncated": 1,
        "stranger": 1,
    }, report["link"]
    assert report["link"]["controllers"] == 1 and report["link"]["authenticated"]
    assert valid - 5 <= report["commands_taken"] <= valid
    assert report["commands_dropped"] == {}  # none reached the driver's rules


@contextlib.contextmanager
def _controller(folder: Path, *args: str) -> Iterator[tuple[ChildProcess, tuple[str, int]]]:
    """`pds controller --backend bridge` waiting for a driver; its bridge address."""
    port = free_udp_port()
    controller = launch(
        "pds controller",
        pds_command(
            "controller",
            "--robot",
            ROBOT,
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            "--no-zenoh-auth",
            "--backend",
            "bridge",
            "--bridge-listen",
            f"127.0.0.1:{port}",
            "--bridge-stale-ms",
            str(RELAXED_MS),
            "--timing-out",
            str(folder / "controller.json"),
            *args,
        ),
    )
    try:
        controller.wait_for_line("waiting for the robot's driver")
        yield controller, ("127.0.0.1", port)
    finally:
        controller.stop()


def _say_hello(driver: ScriptedPeer, controller: tuple[str, int]) -> None:
    """The handshake, as the test's driver: a hello, the challenge, the fresh hello, state 1."""
    driver.socket.sendto(driver.sealed(encode_hello(HELLO)), controller)
    challenge, _ = driver.receive()
    assert isinstance(challenge.message, Challenge) and challenge.peer_boot == driver.end.boot
    driver.peer_boot = challenge.boot
    driver.socket.sendto(driver.sealed(encode_hello(HELLO)), controller)
    driver.socket.sendto(driver.sealed(encode_state(_state(1))), controller)


def test_the_controller_drops_forged_replayed_and_truncated_states(tmp_path: Path) -> None:
    key_file = write_bridge_key(tmp_path / "bridge.key")
    driver = ScriptedPeer("driver", load_bridge_key(key_file))
    answered: set[int] = set()
    with driver.socket, _controller(tmp_path, "--bridge-key", str(key_file)) as (process, at):
        _say_hello(driver, at)
        process.wait_for_line("running")
        captured = b""
        for sequence in range(2, 400):
            sealed = driver.sealed(encode_state(_state(sequence)))
            driver.socket.sendto(sealed, at)
            if sequence == 100:
                captured = sealed
            if sequence == 300:
                forged = bytearray(driver.sealed(encode_state(_state(10**6))))
                forged[50] ^= 0x01  # q changed after sealing
                guessed = BridgeEndpoint("driver", WRONG_KEY).seal(
                    encode_state(_state(10**6)), driver.peer_boot
                )
                for bad in (
                    bytes(forged),
                    captured,
                    driver.sealed(encode_state(_state(10**6)))[:-1],
                    guessed,
                ):
                    driver.socket.sendto(bad, at)
            datagram, _ = driver.receive()
            assert isinstance(datagram.message, Command)
            answered.add(datagram.message.state_sequence)
            time.sleep(0.0005)
        assert process.poll() is None
    link = json.loads((tmp_path / "controller.json").read_text())["link"]
    counters = link["counters"]
    assert counters["rejected_bad_tag"] == 2 and counters["rejected_old_sequence"] == 1, counters
    assert counters["rejected_truncated"] == 1 and link["authenticated"]
    assert 10**6 not in answered and counters["states"] >= 390  # the forged state never used


def test_only_a_fresh_authenticated_hello_with_other_limits_faults_the_controller(
    tmp_path: Path,
) -> None:
    key_file = write_bridge_key(tmp_path / "bridge.key")
    driver = ScriptedPeer("driver", load_bridge_key(key_file))
    other = encode_hello(IMPOSTOR_HELLO)
    with driver.socket, _controller(tmp_path, "--bridge-key", str(key_file)) as (process, at):
        _say_hello(driver, at)
        process.wait_for_line("running")
        # Other limits, but not authenticated (a guessed key), or not fresh (another run's):
        guessed = BridgeEndpoint("driver", WRONG_KEY)
        driver.socket.sendto(guessed.seal(other, driver.peer_boot), at)
        driver.socket.sendto(BridgeEndpoint("driver", driver.end.key).seal(other, 0), at)
        time.sleep(0.5)
        assert process.poll() is None, process.last_lines()
        # The driver's own, fresh: the robot changed under the controller.
        driver.socket.sendto(driver.sealed(other), at)
        code = process.wait(timeout=10)
        output = "\n".join(process.last_lines())
    assert code == 1, output  # the controller's fault exit
    assert "other joints, period or limits" in output


def test_without_bridge_auth_on_both_sides_it_runs(tmp_path: Path) -> None:
    with bridged(tmp_path, bridge_auth=False) as run:
        frames = frames_until(run.link, 1.0)
        status = run.link.status()
        driver = run.driver_report()
        controller = run.controller_report()
    assert status.mode == "running" and frames[-1].passive
    assert not driver["link"]["authenticated"] and not controller["link"]["authenticated"]
    assert "NOT authenticated" in "\n".join(run.driver.last_lines())


@pytest.mark.parametrize(
    ("controller_auth", "driver_auth", "said"),
    [
        ("key", "none", "they carry no tag: the driver runs with --no-bridge-auth"),
        ("none", "key", "they are tagged: the driver has a bridge key"),
        ("key", "other key", "their tag is wrong: the driver has another key"),
    ],
)
def test_sides_that_do_not_agree_on_the_key_get_a_clear_error(
    tmp_path: Path, controller_auth: str, driver_auth: str, said: str
) -> None:
    keys = {
        "key": ("--bridge-key", str(write_bridge_key(tmp_path / "bridge.key"))),
        "other key": ("--bridge-key", str(write_bridge_key(tmp_path / "other.key"))),
        "none": ("--no-bridge-auth",),
    }
    timeout = ("--bridge-connect-timeout-s", "4")
    with (
        _controller(tmp_path, *keys[controller_auth], *timeout) as (controller, at),
        _fake_robot(tmp_path, at, *keys[driver_auth]) as driver,
    ):
        early = controller.wait_for_line("refusing datagrams", timeout_s=3.0)
        code = controller.wait(timeout=10)
        output = "\n".join(controller.last_lines())
        assert driver.poll() is None  # the driver neither
    assert said in early
    assert code == 2 and "no driver said hello" in output and said in output, output


def _pds(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    environment = {k: v for k, v in os.environ.items() if k != "PDS_BRIDGE_KEY_FILE"}
    return subprocess.run(
        [sys.executable, "-m", "pds.clients.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=environment | (env or {}),
    )


@pytest.mark.parametrize(
    "verb",
    [
        ("fake-robot", "--seconds", "0.2"),
        ("controller", "--robot", "r", "--no-zenoh-auth", "--backend", "bridge"),
    ],
)
def test_without_a_key_or_no_bridge_auth_the_commands_refuse_to_start(
    verb: tuple[str, ...],
) -> None:
    result = _pds(*verb)
    assert result.returncode == 2, result.stderr
    assert "no bridge key: give --bridge-key FILE or set PDS_BRIDGE_KEY_FILE" in result.stderr


def test_the_key_comes_from_a_file_or_the_environment_and_must_be_one(tmp_path: Path) -> None:
    made = _pds("bridge-key", str(tmp_path / "bridge.key"))
    assert made.returncode == 0, made.stderr
    key = tmp_path / "bridge.key"
    assert (key.stat().st_mode & 0o777) == 0o600 and len(load_bridge_key(key)) == 32
    again = _pds("bridge-key", str(key))
    assert again.returncode == 2 and "already there (--force replaces it)" in again.stderr
    run = ("fake-robot", "--seconds", "0.2")
    by_env = _pds(*run, env={"PDS_BRIDGE_KEY_FILE": str(key)})
    assert by_env.returncode == 0 and "(authenticated)" in by_env.stdout, by_env.stderr
    (tmp_path / "bad.key").write_text("not hex\n")
    bad = _pds(*run, "--bridge-key", str(tmp_path / "bad.key"))
    assert bad.returncode == 2 and "expected 32 to 128 hex digits" in bad.stderr
    both = _pds(*run, "--bridge-key", str(key), "--no-bridge-auth")
    assert both.returncode == 2 and "give one of them" in both.stderr
