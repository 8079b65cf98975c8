"""Perturbation sessions: limits, watchdog, energy budget and expiry, in controller time."""

from __future__ import annotations

import numpy as np
import pytest

from pds.protocol.commands import SessionLimits
from pds.protocol.state_wire import encode_wrench
from pds.server.service.wrench_sessions import RAMP_S, SILENCE_S, SessionTable


def _push(sequence: int, fy: float) -> bytes:
    return encode_wrench(sequence, 0.0, (0.0, fy, 0.0, 0.0, 0.0, 0.0))


def _applied_y(table: SessionTable, now: float) -> float:
    return float(sum(w[1] for _, w in table.wrenches(now)))


def test_watchdog_ramps_a_silent_session_to_zero() -> None:
    table = SessionTable()
    table.open("hand", SessionLimits(max_force_N=30.0), now_s=0.0)
    assert table.receive("hand", _push(1, 20.0), now_s=0.0) is None
    assert _applied_y(table, SILENCE_S) == 20.0
    assert _applied_y(table, SILENCE_S + RAMP_S / 2) == pytest.approx(10.0)
    assert _applied_y(table, SILENCE_S + RAMP_S) == 0.0
    assert table.receive("hand", _push(2, 20.0), now_s=1.0) is None  # a new message revives it
    assert _applied_y(table, 1.0) == 20.0


def test_rejects_are_counted_and_keep_the_previous_force() -> None:
    table = SessionTable()
    table.open("hand", SessionLimits(max_force_N=30.0), now_s=0.0)
    table.receive("hand", _push(5, 10.0), now_s=0.0)
    reasons = [
        table.receive("hand", _push(6, 31.0), now_s=0.01),
        table.receive("hand", _push(5, 1.0), now_s=0.01),
        table.receive("hand", b"junk", now_s=0.01),
        table.receive("ghost", _push(7, 1.0), now_s=0.01),
    ]
    assert "above the limit 30 N" in str(reasons[0])
    assert "sequence" in str(reasons[1])
    assert "bytes" in str(reasons[2])
    assert "no open session" in str(reasons[3])
    assert table.rejected_total == 4
    assert _applied_y(table, 0.02) == 10.0


def test_energy_budget_stops_the_session() -> None:
    table = SessionTable()
    table.open("hand", SessionLimits(max_force_N=30.0, energy_budget_J=1.0), now_s=0.0)
    table.receive("hand", _push(1, 20.0), now_s=0.0)
    applied = table.wrenches(0.0)
    step = np.array([0.0, 0.03, 0.0, 0.0, 0.0, 0.0])  # 20 N over 3 cm = 0.6 J per call
    assert table.account(applied, step, now_s=0.001) == []
    assert table.account(applied, step, now_s=0.002) == ["hand"]
    assert _applied_y(table, 0.002 + RAMP_S) == 0.0
    assert "budget" in str(table.receive("hand", _push(2, 5.0), now_s=0.01))
    (status,) = table.statuses(0.01)
    assert status.state == "exhausted" and status.work_J == pytest.approx(1.2)


def test_sessions_expire_after_their_ttl() -> None:
    table = SessionTable()
    table.open("hand", SessionLimits(ttl_s=1.0), now_s=0.0)
    table.receive("hand", _push(1, 5.0), now_s=0.95)
    assert _applied_y(table, 0.99) == 5.0
    assert table.wrenches(1.0) == [] and "hand" not in table
