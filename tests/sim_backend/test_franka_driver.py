"""The Franka driver (sim_backend/bridge/franka_driver.py) against a test double of pylibfranka
(tests/sim_backend/pylibfranka_double.py) and a scripted controller over loopback UDP.

(test_franka_robot.py checks the double against pylibfranka's own type stubs, and the fault
tables.)

- A normal run: the hello says what Franka allows, states go out with the measured torque,
  commands come in, and the torque written is the command less the robot's gravity at the state
  it answers, within Franka's torque and rate limits; at a stop the motion ends in the hold.
- No commands: the watchdog holds with joint damping alone (the robot compensates gravity).
- A failure in readOnce or writeOnce (a reflex, the link, a limit, the network, the driver's own
  code) becomes the bridge's fault code in the states, and no torque is written after it.
- Start: no FCI at the address, a robot in a reflex (recovered only with `recover`), a user stop.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from pds.protocol.bridge_wire import (
    BridgeEndpoint,
    Command,
    DriverHello,
    DriverState,
    encode_challenge,
    encode_command,
)
from pds.sim_backend.bridge import franka_driver
from pds.sim_backend.bridge.franka_driver import (
    HOLD_DAMPING_NMS_PER_RAD,
    FrankaDriverOptions,
    FrankaStartError,
    run_franka_driver,
)
from pds.sim_backend.bridge.franka_robot import TORQUE_LIMITS_NM
from pds.sim_backend.bridge.udp import local_address
from tests.sim_backend import pylibfranka_double as double
from tests.sim_backend.pylibfranka_double import ScriptedArm, needs_stubs

TAU_TASK = np.array([0.6, -0.4, 0.3, -0.2, 0.1, -0.1, 0.05])
"""The torque the scripted controller wants on top of gravity [N·m]."""
VELOCITY = np.full(7, 0.1)
"""The double's joint velocities [rad/s]: q moves, so each state's gravity is its own."""
RELAXED_WATCHDOG_MS = 50
"""The watchdog of the runs that are not about it: on a shared 2-core machine a thread can be
descheduled for longer than 5 ms."""
STEP_NM = 1.0
"""Franka's rate limit per 1 ms period [N·m]."""
KEY = b"franka-test-key-" * 2


# The scripted controller.


@dataclass
class Received:
    """A state the scripted controller received, and when [CLOCK_MONOTONIC ns]."""

    state: DriverState
    at_ns: int


@dataclass
class ScriptedController:
    """The controller played by the test, on loopback: it challenges the driver's first hello,
    reads the fresh one and the states, and from then on answers each state it is told to with
    a command (test_bridge_backend.py's ScriptedDriver, reversed), sealed with `KEY`. Its
    torque is the robot's gravity at the state plus `TAU_TASK`, as a controller whose model is
    the robot's would send."""

    gravity: Callable[[np.ndarray], np.ndarray]
    task: np.ndarray = field(default_factory=lambda: TAU_TASK.copy())
    answer: Callable[[DriverState], bool] = lambda state: True
    one_behind: bool = False
    """Answer each state when the next one comes (every command late by a period)."""
    hellos: list[DriverHello] = field(default_factory=list)
    states: list[Received] = field(default_factory=list)
    sent_ns: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.end = BridgeEndpoint("controller", KEY)
        self._driver_boot = 0
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.socket.settimeout(0.02)
        self._done = threading.Event()
        self._sequence = 0
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        return local_address(self.socket)

    def close(self) -> None:
        self._done.set()
        self._thread.join(timeout=5.0)
        self.socket.close()

    def _serve(self) -> None:
        waiting: DriverState | None = None
        while not self._done.is_set():
            try:
                datagram, sender = self.socket.recvfrom(2048)
            except TimeoutError:
                continue
            opened = self.end.open(datagram)
            message = opened.message
            if isinstance(message, DriverHello):
                if opened.peer_boot != self.end.boot:
                    self.socket.sendto(self.end.seal(encode_challenge(), opened.boot), sender)
                else:
                    self._driver_boot = opened.boot
                    self.hellos.append(message)
                continue
            assert isinstance(message, DriverState)
            self.states.append(Received(message, time.monotonic_ns()))
            if not self.hellos or message.fault or not self.answer(message):
                continue
            answered = waiting if self.one_behind else message
            waiting = message
            if answered is not None:
                self._send(answered, sender)

    def _send(self, state: DriverState, driver: tuple[str, int]) -> None:
        self._sequence += 1
        torque = self.gravity(state.q) + self.task
        now = time.monotonic_ns()
        command = Command(self._sequence, now, state.sequence, False, torque)
        self.socket.sendto(self.end.seal(encode_command(command), self._driver_boot), driver)
        self.sent_ns.append(now)


@dataclass
class Run:
    arm: ScriptedArm
    controller: ScriptedController
    report: dict[str, Any]

    @property
    def states(self) -> list[DriverState]:
        return [received.state for received in self.controller.states]

    def torques(self) -> np.ndarray:
        """The torques written until the stop was asked for."""
        return np.array([w.tau for w in self.arm.written if w.period <= self.arm.periods])

    def wind_down(self) -> list[double.Written]:
        """The writes after the stop was asked for: the last ends the motion."""
        return [w for w in self.arm.written if w.period > self.arm.periods]


def _arm(periods: int = 300, **script: Any) -> ScriptedArm:
    return ScriptedArm(threading.Event(), periods, velocity=VELOCITY.copy(), **script)


def _drive(
    arm: ScriptedArm,
    watchdog_ms: int = RELAXED_WATCHDOG_MS,
    **controller: Any,
) -> Run:
    scripted = ScriptedController(controller.pop("gravity", arm.gravity), **controller)
    try:
        options = FrankaDriverOptions(
            controller=scripted.address,
            bridge_key=KEY,
            bind_host="127.0.0.1",
            watchdog_ms=watchdog_ms,
        )
        report = run_franka_driver("192.0.2.1", options, arm.stop, franka=arm.module())
        time.sleep(0.02)  # the last datagrams on their way
    finally:
        scripted.close()
    return Run(arm, scripted, report)


def _assert_within_franka_limits(arm: ScriptedArm) -> None:
    written = np.array([w.tau for w in arm.written])
    steps = np.abs(np.diff(np.vstack([np.zeros(7), written]), axis=0))
    assert steps.max() <= STEP_NM, steps.max()
    assert (np.abs(written) <= TORQUE_LIMITS_NM).all()
    assert arm.misuse == [] and arm.missed_writes == 0


# Runs.


def test_a_normal_run_converts_commands_by_the_robots_gravity_within_franka_limits() -> None:
    run = _drive(_arm(periods=300))
    (hello, *_) = run.controller.hellos
    assert (hello.model, hello.dof, hello.period_us) == ("panda", 7, 1000)
    np.testing.assert_array_equal(hello.torque_limits, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_allclose(hello.torque_rate_limits, 1000.0, atol=1e-2)
    assert hello.torque_rate_limits.max() < 1000.0
    assert run.arm.collision_behaviour == (
        [20.0] * 7,
        [40.0] * 7,
        [20.0] * 6,
        [40.0] * 6,
    )
    assert run.arm.realtime_config == double.RealtimeConfig.kEnforce
    states = run.states
    assert [s.sequence for s in states] == list(range(1, len(states) + 1))
    assert not any(s.fault for s in states)
    first = states[0]
    np.testing.assert_allclose(first.tau_measured, run.arm.gravity(first.q))  # τ_J, as measured
    # The robot's external-wrench estimate travels in the state's wrench block (docs/contact.md).
    assert first.external_wrench is not None
    np.testing.assert_array_equal(first.external_wrench, run.arm.external_wrench)
    following = run.torques()
    # From the first command on, the torque written is the controller's, less gravity.
    start = next(i for i, tau in enumerate(following) if np.allclose(tau, TAU_TASK, atol=1e-9))
    np.testing.assert_allclose(following[start:], np.tile(TAU_TASK, (len(following) - start, 1)))
    assert start < len(following) // 2, start  # the hold until the first command came
    applied = [s.applied_command for s in states]
    assert applied == sorted(applied) and applied[-1] > 200  # the commands applied, echoed
    _assert_within_franka_limits(run.arm)
    # At the stop: no more commands, the watchdog's hold (damping alone), the motion ended.
    *ramp, finished = run.wind_down()
    assert finished.motion_finished and not any(w.motion_finished for w in ramp)
    np.testing.assert_allclose(finished.tau, -HOLD_DAMPING_NMS_PER_RAD * VELOCITY)
    # The last command held until the watchdog, then a step into the hold, within the time a
    # stop may take.
    np.testing.assert_allclose(ramp[0].tau, TAU_TASK)
    since_last_command_ms = (finished.at_s * 1e9 - states[-1].applied_command_time_ns) / 1e6
    assert since_last_command_ms >= RELAXED_WATCHDOG_MS
    since_stop_s = finished.at_s - run.arm.read_times[run.arm.periods - 1]
    assert since_stop_s <= franka_driver.wind_down_s(RELAXED_WATCHDOG_MS) + 0.01
    assert run.report["finished_motion"]
    report = run.report
    assert report["fault"] is None and report["commands_taken"] > 200
    assert report["commands_by_newest_gravity"] == 0 and report["watchdog_trips"] == 1


def test_a_late_command_is_converted_by_the_gravity_of_the_state_it_answers() -> None:
    """Every command answers the state before the newest; the gravity of the newest differs
    (the arm moves), so only the right state's gives the controller's task torque back."""
    run = _drive(_arm(periods=200), one_behind=True)
    following = run.torques()
    start = next(i for i, tau in enumerate(following) if np.allclose(tau, TAU_TASK, atol=1e-9))
    np.testing.assert_allclose(
        following[start:], np.tile(TAU_TASK, (len(following) - start, 1)), rtol=0, atol=1e-9
    )
    assert run.report["late_commands"] > 100
    _assert_within_franka_limits(run.arm)


def test_a_command_beyond_frankas_limits_is_clipped_and_spread_at_the_rate_limit() -> None:
    big = np.array([100.0, 0.0, 0.0, 0.0, 20.0, 0.0, 0.0])
    run = _drive(_arm(periods=250), task=big)
    following = run.torques()
    np.testing.assert_allclose(following[-1], [87, 0, 0, 0, 12, 0, 0], atol=1e-9)
    _assert_within_franka_limits(run.arm)
    assert run.report["clipped_torque"] > 0 and run.report["clipped_rate"] > 80
    # A stop from 87 N·m: the watchdog, then 88 periods down into the hold, then the end.
    *ramp, finished = run.wind_down()
    assert finished.motion_finished and len(ramp) > 87
    np.testing.assert_allclose(finished.tau, -HOLD_DAMPING_NMS_PER_RAD * VELOCITY, atol=1e-9)


def test_the_first_torque_is_within_the_rate_limit_of_zero_even_if_a_command_came_first() -> None:
    """Franka starts from τ_J_d = 0. `DriverSafety` alone would write a command taken before its
    first torque unlimited; the driver makes zero the torque it limits from."""
    arm = _arm()
    franka = arm.module()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        options = FrankaDriverOptions(
            controller=sink.getsockname()[:2], bridge_key=KEY, bind_host="127.0.0.1"
        )
        robot, model, _ = franka_driver.connect(franka, "192.0.2.1", options)
        driver = franka_driver._FrankaDriver(franka, robot, model, options)
        try:
            driver._start_from_zero()
            big = Command(1, 0, 0, False, np.full(7, 80.0))
            assert driver.safety.offer(big, time.monotonic_ns())
            first = driver.safety.torque(time.monotonic_ns(), np.zeros(7), np.zeros(7))
        finally:
            driver.link.close()
    np.testing.assert_allclose(first, np.full(7, STEP_NM), atol=1e-5)


def test_without_commands_the_watchdog_holds_with_joint_damping_alone() -> None:
    watchdog_ms = 20
    answered = 100
    run = _drive(
        _arm(periods=250), watchdog_ms=watchdog_ms, answer=lambda s: s.sequence <= answered
    )
    last_command_ns = run.controller.sent_ns[-1]
    holding = [r for r in run.controller.states if r.state.holding and r.at_ns > last_command_ns]
    silence_ms = (holding[0].state.driver_time_ns - last_command_ns) / 1e6
    assert watchdog_ms - 1.0 <= silence_ms <= watchdog_ms + 30.0, silence_ms  # a shared machine
    hold = -HOLD_DAMPING_NMS_PER_RAD * VELOCITY  # no gravity in it: the robot adds its own
    held = run.torques()[-20:]
    np.testing.assert_allclose(held, np.tile(hold, (20, 1)), rtol=0, atol=1e-9)
    _assert_within_franka_limits(run.arm)
    assert run.report["watchdog_trips"] == 1 and run.report["fault"] is None


@pytest.mark.parametrize(
    ("script", "code"),
    [
        ({"fault_in": "readOnce", "fault_errors": ("joint_reflex",)}, 2),
        ({"fault_in": "writeOnce", "fault_errors": ("cartesian_reflex",)}, 2),
        ({"fault_errors": ("communication_constraints_violation",)}, 3),
        ({"fault_errors": ("joint_velocity_violation",)}, 4),
        ({"fault_mode": "UserStopped"}, 2),
        ({"fault_exception": "NetworkException", "fault_mode": "Other"}, 3),
        ({"fault_in": "writeOnce", "fault_errors": ("base_acceleration_invalid_reading",)}, 2),
        ({"fault_mode": "Idle", "fault_errors": ("base_acceleration_invalid_reading",)}, 5),
    ],
    ids=[
        "reflex-in-readOnce",
        "reflex-in-writeOnce",
        "communication",
        "limit",
        "user-stop",
        "network",
        "unknown-flag-in-a-reflex",
        "unknown-flag",
    ],
)
def test_a_failure_becomes_the_fault_code_and_no_torque_is_written_after_it(
    script: dict[str, Any], code: int
) -> None:
    fault_at = 80
    run = _drive(_arm(periods=200, fault_at=fault_at, **script))
    arm = run.arm
    assert max(w.period for w in arm.written) == fault_at - 1  # nothing written at or after it
    assert arm.misuse == []  # the ActiveControl was let go, never used again
    assert arm.reads_outside > 50  # the robot's state, read with Robot.read_once
    states = run.states
    faulted = [s for s in states if s.fault]
    assert faulted and all(s.fault == code and s.holding for s in faulted)
    assert all(s.fault == code for s in states[states.index(faulted[0]) :])
    assert faulted[0].sequence >= fault_at
    fault = run.report["fault"]
    assert fault["code"] == code and fault["errors"] == sorted(script.get("fault_errors", ()))
    assert fault["robot_mode"] == script.get("fault_mode", "Reflex")
    assert not run.report["finished_motion"]
    _assert_within_franka_limits(arm)


def test_a_failure_of_the_drivers_own_code_is_a_driver_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    convert = franka_driver._FrankaDriver._without_gravity
    calls = []

    def failing(self: Any, command: Command, newest: np.ndarray) -> Command:
        calls.append(command)
        if len(calls) > 50:
            raise ArithmeticError("a bug")
        return convert(self, command, newest)

    monkeypatch.setattr(franka_driver._FrankaDriver, "_without_gravity", failing)
    run = _drive(_arm(periods=150))
    fault = run.report["fault"]
    assert fault["code"] == 5 and "ArithmeticError: a bug" in fault["exception"]
    assert run.arm.misuse == [] and run.states[-1].fault == 5
    _assert_within_franka_limits(run.arm)


# Start.


def _start(arm: ScriptedArm, **options: Any) -> dict[str, Any]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sink:
        sink.bind(("127.0.0.1", 0))
        driver_options = FrankaDriverOptions(
            controller=sink.getsockname()[:2], bridge_key=KEY, bind_host="127.0.0.1", **options
        )
        return run_franka_driver("192.0.2.1", driver_options, arm.stop, franka=arm.module())


def test_without_fci_at_the_address_it_says_so() -> None:
    with pytest.raises(FrankaStartError, match=r"192\.0\.2\.1: .*Connection to FCI refused"):
        _start(_arm(refuse_connection=True))


def test_a_robot_in_a_reflex_is_recovered_only_when_asked() -> None:
    with pytest.raises(FrankaStartError, match=r"in a reflex .* --recover"):
        _start(_arm(start_mode="Reflex"))
    arm = _arm(periods=50, start_mode="Reflex")
    report = _start(arm, recover=True)
    assert arm.recoveries == 1 and report["recovered_at_start"] and report["fault"] is None


def test_a_user_stopped_robot_or_one_that_will_not_start_is_refused() -> None:
    with pytest.raises(FrankaStartError, match="user-stopped"):
        _start(_arm(start_mode="UserStopped"))
    with pytest.raises(FrankaStartError, match=r"would not start torque control.*Guiding"):
        _start(_arm(start_mode="Guiding"))


def test_without_realtime_it_asks_libfranka_to_ignore_it() -> None:
    arm = _arm(periods=20)
    _start(arm, realtime=False)
    assert arm.realtime_config == double.RealtimeConfig.kIgnore


# The command line.


def _pds(*args: str, prelude: str = "") -> subprocess.CompletedProcess[str]:
    code = f"import sys\n{prelude}\nfrom pds.clients.cli import main\nsys.exit(main(sys.argv[1:]))"
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120
    )


def test_the_command_line_without_pylibfranka_names_the_extra() -> None:
    result = _pds(
        "franka-driver",
        "--robot-ip",
        "192.0.2.1",
        "--controller",
        "127.0.0.1:7600",
        "--no-bridge-auth",
        prelude="sys.modules['pylibfranka'] = None  # as if not installed",
    )
    assert result.returncode == 2, result.stderr
    assert "pip install 'pds[franka]'" in result.stderr


def test_the_command_line_refuses_a_bad_watchdog() -> None:
    result = _pds("franka-driver", "--robot-ip", "x", "--controller", "h:1", "--watchdog-ms", "0")
    assert result.returncode == 2 and "--watchdog-ms" in result.stderr


@needs_stubs
def test_the_command_line_with_pylibfranka_reports_a_robot_it_cannot_reach() -> None:
    """The real library, on loopback where no FCI listens: libfranka refuses at once."""
    result = _pds(
        "franka-driver",
        "--robot-ip",
        "127.0.0.1",
        "--controller",
        "127.0.0.1:7600",
        "--no-realtime",
        "--no-bridge-auth",
    )
    assert result.returncode == 1, result.stderr
    assert "Connection to FCI refused" in result.stderr


@pytest.fixture(autouse=True)
def _no_threads_left() -> Iterator[None]:
    before = threading.active_count()
    yield
    assert threading.active_count() <= before
