"""Perturbation sessions: capabilities, limits, watchdog, the hard energy budget and expiry, in
controller time."""

from __future__ import annotations

import numpy as np
import pytest

from pds.protocol.commands import SessionGrant, SessionLimits, TeleopSettings
from pds.protocol.robots import InteractionBounds
from pds.protocol.state_wire import (
    TELEOP_MASTER_CONTEXT,
    TELEOP_SLAVE_CONTEXT,
    WrenchSigner,
    encode_wrench,
)
from pds.protocol.wave_channel import WaveMaster, WaveSettings
from pds.server.service.session_bounds import MAX_OPEN_SESSIONS
from pds.server.service.session_port import solve3
from pds.server.service.wrench_session import (
    RAMP_IN_S,
    RAMP_S,
    SILENCE_S,
    PortMotion,
    SessionRefusedError,
)
from pds.server.service.wrench_sessions import SessionTable

ROBOT = "arm1"
WIDE = InteractionBounds(
    max_force_N=1e4,
    max_torque_Nm=1e3,
    energy_per_window_J=1e6,
    identity_energy_per_window_J=1e6,
    session_opens_per_minute=1e6,
)
"""Bounds no test of one session's own limits reaches."""


def _open(table: SessionTable, **limits: float) -> SessionGrant:
    return table.open(SessionLimits(**limits), "hand", now_s=0.0)


def _push(grant: SessionGrant, sequence: int, fy: float, my: float = 0.0) -> bytes:
    signer = WrenchSigner(grant.key, ROBOT, grant.session)
    return encode_wrench(sequence, 0.0, (0.0, fy, 0.0, 0.0, my, 0.0), signer)


def _applied_y(table: SessionTable, now: float) -> float:
    return float(sum(w[1] for _, w in table.wrenches(now, None)))


def test_watchdog_ramps_a_silent_session_to_zero() -> None:
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = _open(table, max_force_N=30.0)
    assert table.receive(grant.session, _push(grant, 1, 20.0), now_s=0.0) is None
    assert _applied_y(table, SILENCE_S) == 20.0
    assert _applied_y(table, SILENCE_S + RAMP_S / 2) == pytest.approx(10.0)
    assert _applied_y(table, SILENCE_S + RAMP_S) == 0.0
    assert table.receive(grant.session, _push(grant, 2, 20.0), now_s=1.0) is None  # revived
    assert _applied_y(table, 1.0) == 0.0  # ramping in again, from what was applied
    assert _applied_y(table, 1.0 + RAMP_IN_S / 2) == pytest.approx(10.0)
    assert _applied_y(table, 1.0 + RAMP_IN_S) == 20.0


def test_a_session_ramps_in_from_its_first_message() -> None:
    """No session's force arrives as a step: from zero to the message's over RAMP_IN_S."""
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = _open(table, max_force_N=30.0)
    assert _applied_y(table, 0.0) == 0.0  # no message yet
    table.receive(grant.session, _push(grant, 1, 30.0), now_s=0.5)
    ramp = [_applied_y(table, 0.5 + k * RAMP_IN_S / 4) for k in range(6)]
    assert ramp == pytest.approx([0.0, 7.5, 15.0, 22.5, 30.0, 30.0])
    # A message while it is held does not restart the ramp.
    table.receive(grant.session, _push(grant, 2, 30.0), now_s=0.55)
    assert _applied_y(table, 0.55) == 30.0


def test_rejects_are_counted_and_keep_the_previous_force() -> None:
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = _open(table, max_force_N=30.0, max_torque_Nm=1.0)
    table.receive(grant.session, _push(grant, 5, 10.0), now_s=0.0)
    reasons = [
        table.receive(grant.session, _push(grant, 6, 31.0), now_s=0.01),
        table.receive(grant.session, _push(grant, 7, 1.0, my=200.0), now_s=0.01),
        table.receive(grant.session, _push(grant, 5, 1.0), now_s=0.01),
        table.receive(grant.session, b"junk", now_s=0.01),
        table.receive("0123456789abcdef", _push(grant, 8, 1.0), now_s=0.01),
    ]
    assert [r.reason if r else None for r in reasons] == [
        "over_limit",
        "over_limit",
        "stale_sequence",
        "malformed",
        "unknown_session",
    ]
    assert "above the limit 30 N" in str(reasons[0])
    assert "torque 200 N m above the limit 1 N m" in str(reasons[1])
    assert table.rejected_total == 5
    assert _applied_y(table, 0.05) == 10.0


def test_only_the_key_holder_feeds_closes_or_inspects_a_session() -> None:
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = _open(table)
    other = _open(table)
    forged = SessionGrant(**{**grant.model_dump(), "key": other.key})
    # A message signed with another key is rejected before its sequence is believed: even the
    # largest sequence cannot lock the owner out.
    rejected = table.receive(grant.session, _push(forged, 2**64 - 1, 5.0), now_s=0.0)
    assert rejected is not None and rejected.reason == "bad_tag"
    assert table.receive(grant.session, _push(grant, 1, 5.0), now_s=0.0) is None
    # The same message on another session's key does not verify there either.
    misdirected = table.receive(other.session, _push(grant, 2, 5.0), now_s=0.0)
    assert misdirected is not None and misdirected.reason == "bad_tag"
    for attempt in (table.close, table.owned):
        with pytest.raises(SessionRefusedError, match="with that key") as refused:
            attempt(grant.session, other.key)
        assert refused.value.reason == "bad_key"
    assert table.owned(grant.session, grant.key).messages == 1
    table.close(grant.session, grant.key)
    assert len(table) == 1


def test_sessions_have_controller_made_ids_and_keys_and_a_cap() -> None:
    table = SessionTable(ROBOT, bounds=WIDE)
    grants = [_open(table) for _ in range(MAX_OPEN_SESSIONS)]
    assert len({g.session for g in grants}) == len({g.key for g in grants}) == MAX_OPEN_SESSIONS
    assert all(len(g.key) == 43 for g in grants)  # 256 random bits
    with pytest.raises(SessionRefusedError, match=f"{MAX_OPEN_SESSIONS} sessions are open"):
        _open(table)
    table.close(grants[0].session, grants[0].key)
    _open(table)
    assert all(s.label == "hand" for s in table.statuses(0.0))


def _motion(period: float = 1e-3, mass_kg: float = 5.0) -> PortMotion:
    """A point mass at rest: a held wrench W moves it by ½ dt² W / m."""
    return PortMotion(np.zeros(6), np.eye(6) * 0.5 * period**2 / mass_kg)


def test_the_energy_budget_is_a_hard_bound() -> None:
    """A 200 N push with a 5 J budget on a 5 kg point mass, stepped exactly (constant force
    over each tick): the work never exceeds the budget, and once spent the force is zero at
    once, with no fade."""
    period, mass = 1e-3, 5.0
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = _open(table, max_force_N=200.0, energy_budget_J=5.0)
    response = _motion(period, mass).response
    velocity = np.zeros(6)
    forces = []
    for tick in range(200):
        now = tick * period
        table.receive(grant.session, _push(grant, tick + 1, 200.0), now_s=now)
        # Free of forces, the mass coasts: the prediction is exact here.
        applied = table.wrenches(now, PortMotion(velocity * period, response))
        wrench = applied[0][1]
        displacement = velocity * period + response @ wrench
        velocity = velocity + period * wrench / mass
        table.account(applied, displacement, now + period)
        forces.append(wrench[1])
    (status,) = table.statuses(0.2)
    assert status.state == "exhausted"
    assert status.work_J <= 5.0 + 1e-12
    assert status.work_J == pytest.approx(5.0, abs=1e-9)
    spent = forces.index(0.0, 1)  # after the ramp-in, which starts at zero
    assert forces[spent - 2] == 200.0 and 0.0 < forces[spent - 1] < 200.0  # one scaled tick
    assert all(f == 0.0 for f in forces[spent:])
    rejected = table.receive(grant.session, _push(grant, 999, 5.0), now_s=0.2)
    assert rejected is not None and rejected.reason == "budget_spent"


def test_sessions_expire_after_their_ttl() -> None:
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = table.open(SessionLimits(ttl_s=1.0), "", now_s=0.0)
    table.receive(grant.session, _push(grant, 1, 5.0), now_s=0.95)
    assert _applied_y(table, 0.99) == 5.0
    assert table.expire(1.0) == ["(unlabelled)"]
    assert table.wrenches(1.0, None) == [] and len(table) == 0


def _two_port_push(grant: SessionGrant, sequence: int, fy: float, energy_in: float | None) -> bytes:
    signer = WrenchSigner(grant.key, ROBOT, grant.session)
    return encode_wrench(sequence, 0.0, (0.0, fy, 0.0, 0.0, 0.0, 0.0), signer, energy_in)


def _push_point_mass(table: SessionTable, grant: SessionGrant, reported_J: float) -> list[float]:
    """200 N pushes on a 5 kg point mass for 0.2 s, the client reporting `reported_J` in."""
    period, mass = 1e-3, 5.0
    response = _motion(period, mass).response
    velocity = np.zeros(6)
    forces = []
    for tick in range(200):
        now = tick * period
        table.receive(grant.session, _two_port_push(grant, tick + 1, 200.0, reported_J), now)
        applied = table.wrenches(now, PortMotion(velocity * period, response))
        wrench = applied[0][1]
        displacement = velocity * period + response @ wrench
        velocity = velocity + period * wrench / mass
        table.account(applied, displacement, now + period)
        forces.append(float(wrench[1]))
    return forces


def test_an_enforcing_session_delivers_no_more_than_its_client_put_in() -> None:
    """The passivity controller scales the wrench to the observer's margin E_in − E_out: the
    session is not spent (unlike a budget), it only waits for more reported input."""
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = table.open(
        SessionLimits(max_force_N=200.0, energy_budget_J=100.0, passivity="enforce"), "", 0.0
    )
    forces = _push_point_mass(table, grant, reported_J=0.5)
    (status,) = table.statuses(0.2)
    assert status.delivered_J == pytest.approx(0.5, abs=1e-9)
    assert status.passivity_margin_J >= -1e-12 and table.worst_margin_J >= -1e-12
    assert status.state != "exhausted" and status.passivity_interventions > 0
    assert forces[0] == 0.0 and forces[-1] == 0.0  # ramped in, then held to the margin
    ((kind, detail),) = table.passivity_events(0.2, tolerance_J=0.01)
    assert kind == "passivity_limited" and "0.500 J delivered of 0.500 J put in" in detail
    assert table.passivity_events(0.3, tolerance_J=0.01) == []  # nothing new, nor a second yet
    # More reported input lets the port deliver again.
    table.receive(grant.session, _two_port_push(grant, 1000, 200.0, 2.0), 0.2)
    assert table.wrenches(0.2, None)[0][1][1] == 200.0


def test_an_observing_session_changes_nothing_and_records_the_energy_made() -> None:
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = table.open(
        SessionLimits(max_force_N=200.0, energy_budget_J=1000.0, passivity="observe"), "", 0.0
    )
    forces = _push_point_mass(table, grant, reported_J=0.5)
    (status,) = table.statuses(0.2)
    ramp = round(RAMP_IN_S / 1e-3)
    assert forces[:ramp] == pytest.approx([200.0 * k / ramp for k in range(ramp)])
    assert all(f == 200.0 for f in forces[ramp:])
    assert status.delivered_J > 10.0 and status.passivity_interventions == 0
    assert table.worst_margin_J == pytest.approx(0.5 - status.delivered_J)
    ((kind, detail),) = table.passivity_events(0.2, tolerance_J=0.01)
    assert kind == "port_active" and "the network made energy" in detail
    assert table.passivity_events(5.0, tolerance_J=0.01) == []  # once
    assert table.port_totals() == (0.5, status.delivered_J, 0)
    table.close(grant.session, grant.key)
    assert table.port_totals() == (0.5, status.delivered_J, 0)  # closed sessions still count


def test_a_two_port_session_refuses_messages_without_energy_or_with_less() -> None:
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = table.open(SessionLimits(passivity="enforce"), "", 0.0)
    assert table.receive(grant.session, _two_port_push(grant, 1, 5.0, 1.0), 0.0) is None
    missing = table.receive(grant.session, _two_port_push(grant, 2, 5.0, None), 0.0)
    decreased = table.receive(grant.session, _two_port_push(grant, 3, 9.0, 0.5), 0.0)
    assert missing is not None and missing.reason == "energy_missing"
    assert decreased is not None and decreased.reason == "energy_decreased"
    assert "may only grow" in str(decreased)
    (status,) = table.statuses(0.05)
    assert (status.rejected, status.energy_in_J, status.force_N[1]) == (2, 1.0, 5.0)


def test_a_force_source_session_ignores_a_reported_energy() -> None:
    table = SessionTable(ROBOT, bounds=WIDE)
    grant = _open(table)
    assert table.receive(grant.session, _two_port_push(grant, 1, 5.0, 3.0), 0.0) is None
    assert table.statuses(0.0)[0].energy_in_J == 0.0


def _teleop_table() -> tuple[SessionTable, SessionGrant]:
    table = SessionTable(ROBOT, bounds=WIDE)
    limits = SessionLimits(teleop=TeleopSettings(impedance_N_s_m=50.0, lam_per_s=2.0))
    return table, table.open(limits, "teleop", 0.0)


def _master_packet(grant: SessionGrant, impedance: float = 50.0, context: bytes = b"") -> bytes:
    wave = WaveMaster(WaveSettings(impedance=impedance, lam=2.0, gain=100.0, period_s=2e-3, axes=3))
    packet = wave.step(0.0, np.array([0.0, 0.01, 0.0]), np.zeros(3)).packet
    signer = WrenchSigner(grant.key, ROBOT, grant.session, context or TELEOP_MASTER_CONTEXT)
    return signer.sign(packet)


def test_a_teleoperation_session_takes_signed_master_packets_and_drives_the_slave() -> None:
    table, grant = _teleop_table()
    assert grant.teleop_master_key == f"pds/{ROBOT}/teleop/{grant.session}/master"
    assert table.receive_teleop(grant.session, _master_packet(grant), 0.0) is None
    table.step_teleop(0.0, np.array([0.5, 0.0, 0.4]), np.zeros(3), np.zeros(3))
    ((key, packet),) = table.take_outgoing()
    assert key == grant.teleop_slave_key and table.take_outgoing() == []
    slave = WrenchSigner(grant.key, ROBOT, grant.session, TELEOP_SLAVE_CONTEXT)
    assert slave.open(packet) is not None
    (status,) = table.statuses(0.0)
    assert status.teleop is not None and status.teleop.origin_m == [0.5, 0.0, 0.4]
    assert status.teleop.received == 1 and status.teleop.stored_energy_J >= 0.0


def test_a_teleoperation_session_refuses_what_is_not_its_masters() -> None:
    table, grant = _teleop_table()
    for payload, reason in [
        (_master_packet(grant, context=TELEOP_SLAVE_CONTEXT), "bad_tag"),  # played back
        (_master_packet(grant)[:-1] + b"\x00", "bad_tag"),
        (_master_packet(grant, impedance=10.0), "mismatch"),  # another b than the session's
        (_push(grant, 1, 5.0), "not_teleop"),  # a wrench message on the wrench key
    ]:
        receive = table.receive if reason == "not_teleop" else table.receive_teleop
        rejected = receive(grant.session, payload, 0.0)
        assert rejected is not None and rejected.reason == reason, (reason, rejected)
    (status,) = table.statuses(0.0)
    assert status.rejected == 4 and status.teleop is not None and status.teleop.received == 0
    plain = _open(table)
    refused = table.receive_teleop(plain.session, _master_packet(grant), 0.0)
    assert refused is not None and refused.reason == "not_teleop"


def test_solve3_solves_a_symmetric_positive_definite_system() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        root = rng.normal(size=(3, 3))
        matrix = root @ root.T + 0.1 * np.eye(3)
        vector = rng.normal(size=3)
        assert np.allclose(solve3(matrix, vector), np.linalg.solve(matrix, vector), atol=1e-10)
