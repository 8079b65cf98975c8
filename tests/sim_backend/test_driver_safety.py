"""The driver's own rules (sim_backend/bridge/driver_safety.py): its watchdog holds, commands
out of order are dropped, and the torque it writes never breaks its torque or rate limit —
into a hold, out of it, and on a command that jumps."""

from __future__ import annotations

import numpy as np
import pytest

from pds.protocol.bridge_wire import Command
from pds.sim_backend.bridge.driver_safety import DriverSafety

DOF = 3
PERIOD_NS = 1_000_000
GRAVITY = np.array([10.0, -5.0, 1.0])
LIMITS = np.array([50.0, 50.0, 20.0])
RATE = 1000.0  # N·m/s: 1 N·m per 1 ms period
ZERO = np.zeros(DOF)


def _safety(watchdog_ms: float = 5.0) -> DriverSafety:
    return DriverSafety(
        DOF,
        PERIOD_NS / 1e9,
        watchdog_ms / 1e3,
        LIMITS,
        np.full(DOF, RATE),
        lambda q, dq: GRAVITY - 5.0 * dq,
    )


def _command(sequence: int, torque: np.ndarray, hold: bool = False) -> Command:
    return Command(sequence, sequence * PERIOD_NS, sequence, hold, np.asarray(torque, float))


def test_it_holds_until_a_command_comes_and_writes_the_hold_at_once() -> None:
    safety = _safety()
    assert np.array_equal(safety.torque(0, ZERO, ZERO), GRAVITY) and safety.holding
    safety.offer(_command(1, GRAVITY), PERIOD_NS)
    safety.torque(PERIOD_NS, ZERO, ZERO)
    assert not safety.holding


def test_the_watchdog_holds_after_its_silence_and_a_fresh_command_ends_it() -> None:
    safety = _safety(watchdog_ms=5.0)
    safety.torque(0, ZERO, ZERO)
    safety.offer(_command(1, GRAVITY), 0)
    for k in range(1, 5):
        safety.torque(k * PERIOD_NS, ZERO, ZERO)
        assert not safety.holding, k
    safety.torque(5 * PERIOD_NS, ZERO, ZERO)
    assert safety.holding
    (trip,) = safety.counters.trips
    assert trip.silence_ns == 5 * PERIOD_NS and trip.last_command == 1
    assert trip.silence_before_ns == 4 * PERIOD_NS
    safety.offer(_command(2, GRAVITY), 9 * PERIOD_NS)
    safety.torque(9 * PERIOD_NS, ZERO, ZERO)
    assert not safety.holding and len(safety.counters.trips) == 1


def test_a_late_period_trips_the_watchdog_at_once_and_records_the_silence_before() -> None:
    safety = _safety(watchdog_ms=5.0)
    safety.torque(0, ZERO, ZERO)
    safety.offer(_command(1, GRAVITY), 0)
    safety.torque(3 * PERIOD_NS, ZERO, ZERO)
    safety.torque(12 * PERIOD_NS, ZERO, ZERO)  # the driver itself was 9 periods late
    (trip,) = safety.counters.trips
    assert (trip.silence_before_ns, trip.silence_ns) == (3 * PERIOD_NS, 12 * PERIOD_NS)


def test_a_command_not_newer_than_the_last_is_dropped() -> None:
    safety = _safety()
    assert safety.offer(_command(5, GRAVITY), 0)
    assert not safety.offer(_command(5, GRAVITY + 1), 0)
    assert not safety.offer(_command(3, GRAVITY + 1), 0)
    assert not safety.offer(_command(6, np.zeros(DOF + 1)), 0)
    assert safety.last_command is not None and safety.last_command.sequence == 5
    assert safety.counters.dropped == {"out_of_order": 2, "wrong_joints": 1}


def test_a_new_controllers_commands_are_ordered_afresh() -> None:
    """A restarted controller's sequence starts again: once the link follows it, its first
    command is taken, and order holds among its own."""
    safety = _safety()
    assert safety.offer(_command(500, GRAVITY), 0)
    assert not safety.offer(_command(1, GRAVITY), PERIOD_NS)
    safety.follow_new_controller()
    assert safety.offer(_command(1, GRAVITY), 2 * PERIOD_NS)
    assert not safety.offer(_command(1, GRAVITY), 3 * PERIOD_NS)
    assert safety.last_command is not None and safety.last_command.sequence == 1
    assert safety.counters.dropped["out_of_order"] == 2


def test_a_command_that_jumps_is_spread_over_periods_at_the_rate_limit() -> None:
    safety = _safety()
    safety.torque(0, ZERO, ZERO)
    jumped = GRAVITY + np.array([30.0, 0.0, 0.0])
    written = []
    for k in range(1, 40):
        safety.offer(_command(k, jumped), k * PERIOD_NS)
        written.append(safety.torque(k * PERIOD_NS, ZERO, ZERO))
    steps = np.abs(np.diff([GRAVITY, *written], axis=0))
    assert steps.max() <= RATE * PERIOD_NS / 1e9 + 1e-12
    assert written[-1][0] == GRAVITY[0] + 30.0  # it gets there, 1 N·m a period
    assert safety.counters.clipped_rate == 29  # the 30th step is exactly the last 1 N·m
    assert safety.counters.max_rate_Nm_per_s == RATE


def test_the_torque_limit_clips_what_the_controller_asks() -> None:
    safety = _safety()
    safety.torque(0, ZERO, ZERO)
    for k in range(1, 200):
        safety.offer(_command(k, np.array([500.0, -500.0, 0.0])), k * PERIOD_NS)
        torque = safety.torque(k * PERIOD_NS, ZERO, ZERO)
    assert np.array_equal(torque, [50.0, -50.0, 0.0])
    assert safety.counters.clipped_torque == 199


def test_into_the_hold_the_torque_ramps_too() -> None:
    """A stall in mid-motion: the watchdog's hold comes at the rate limit, not as a step."""
    safety = _safety(watchdog_ms=2.0)
    safety.torque(0, ZERO, ZERO)
    far = GRAVITY + np.array([8.0, -8.0, 4.0])
    for k in range(1, 20):
        safety.offer(_command(k, far), k * PERIOD_NS)
        safety.torque(k * PERIOD_NS, ZERO, ZERO)
    before = safety.torque(20 * PERIOD_NS, ZERO, ZERO)
    assert np.array_equal(before, far)
    written = [safety.torque(k * PERIOD_NS, ZERO, ZERO) for k in range(21, 40)]
    assert safety.holding
    steps = np.abs(np.diff([before, *written], axis=0))
    assert steps.max() <= 1.0 + 1e-12 and np.allclose(written[-1], GRAVITY)


def test_the_hold_flag_and_a_fault_hold() -> None:
    safety = _safety()
    safety.torque(0, ZERO, ZERO)
    safety.offer(_command(1, GRAVITY, hold=True), 0)
    safety.torque(PERIOD_NS, ZERO, ZERO)
    assert safety.holding
    safety.offer(_command(2, GRAVITY), PERIOD_NS)
    safety.set_fault(1)
    safety.torque(2 * PERIOD_NS, ZERO, ZERO)
    assert safety.holding and safety.fault == 1


def test_a_command_offered_before_the_first_period_is_not_written_unlimited() -> None:
    """The first period holds; the command comes in from there at the rate limit."""
    safety = _safety()
    safety.offer(_command(1, GRAVITY + 40.0), 0)
    first = safety.torque(0, ZERO, ZERO)
    assert np.array_equal(first, GRAVITY) and safety.holding
    safety.offer(_command(2, GRAVITY + 40.0), PERIOD_NS)
    second = safety.torque(PERIOD_NS, ZERO, ZERO)
    assert not safety.holding and np.abs(second - first).max() == pytest.approx(1.0)
