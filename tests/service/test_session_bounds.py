"""The robot's bounds over all its sessions together (`InteractionBounds`): the summed wrench,
the energy in every rolling window per robot and per identity, the operator's slot, the rate
of opens, the lifetime cap and revocation, on the controller's own `SessionTable` in
controller time, with a point mass for the arm."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pds.protocol.commands import SessionGrant, SessionLimits
from pds.protocol.keys import OPERATOR_IDENTITY
from pds.protocol.robots import IIWA14, InteractionBounds
from pds.protocol.state_wire import WrenchSigner, encode_wrench
from pds.server.service.session_bounds import (
    MAX_OPEN_SESSIONS,
    OPERATOR_SLOTS,
    OpenRate,
    RollingEnergy,
    SessionBounds,
    worst_work,
)
from pds.server.service.wrench_session import PortMotion, SessionRefusedError
from pds.server.service.wrench_sessions import SessionTable

ROBOT = "arm1"
PERIOD_S = 1e-3
MASS_KG = 5.0
STRONG = SessionLimits(max_force_N=200.0, max_torque_Nm=50.0, energy_budget_J=1000.0)
"""A session at the largest limits any session gets."""


def _bounds(**figures: float) -> InteractionBounds:
    """The iiwa's force bounds, and budgets and a rate high enough to stay out of the way
    unless a test sets them."""
    wide = {
        "energy_per_window_J": 1e6,
        "identity_energy_per_window_J": 1e6,
        "session_opens_per_minute": 1e6,
    }
    chosen = {**wide, **figures}
    chosen["identity_energy_per_window_J"] = min(
        chosen["identity_energy_per_window_J"], chosen["energy_per_window_J"]
    )
    return InteractionBounds(
        max_force_N=IIWA14.interaction.max_force_N,
        max_torque_Nm=IIWA14.interaction.max_torque_Nm,
        **chosen,
    )


def _message(grant: SessionGrant, sequence: int, wrench: tuple[float, ...]) -> bytes:
    return encode_wrench(sequence, 0.0, wrench, WrenchSigner(grant.key, ROBOT, grant.session))


class PointMass:
    """The end effector as a free 5 kg point mass, stepped exactly under a wrench held over
    each tick (the sessions' prediction is exact for it), the table's wrenches applied and
    booked each tick; each tick's applied wrenches and displacement are kept."""

    def __init__(self, table: SessionTable) -> None:
        self.table = table
        self.velocity = np.zeros(6)
        self.response = np.eye(6) * 0.5 * PERIOD_S**2 / MASS_KG
        self.ticks: list[tuple[list[tuple[str, np.ndarray]], np.ndarray]] = []
        """Per tick: (identity, wrench applied) of each session, and the displacement."""

    def run(self, pushes: dict[str, tuple[float, ...]], grants: list[SessionGrant], ticks: int):
        for _ in range(ticks):
            k = len(self.ticks)
            now = k * PERIOD_S
            for grant in grants:
                self.table.receive(
                    grant.session, _message(grant, k + 1, pushes[grant.session]), now
                )
            motion = PortMotion(self.velocity * PERIOD_S, self.response)
            applied = self.table.wrenches(now, motion if k else None)
            total = np.sum([w for _s, w in applied], axis=0)
            displacement = self.velocity * PERIOD_S + self.response @ total
            self.velocity = self.velocity + PERIOD_S * total / MASS_KG
            self.table.account(applied, displacement, now + PERIOD_S)
            self.ticks.append(([(s.identity, w.copy()) for s, w in applied], displacement))

    def totals(self) -> np.ndarray:
        """The summed wrench of each tick, shape (ticks, 6)."""
        return np.array([np.sum([w for _i, w in applied], axis=0) for applied, _d in self.ticks])

    def positive_work(self, identity: str | None = None) -> np.ndarray:
        """Each tick's positive work of all sessions, or of one identity's, shape (ticks,)."""
        work = []
        for applied, displacement in self.ticks:
            wrenches = [w for i, w in applied if identity is None or i == identity]
            total = np.sum(wrenches, axis=0) if wrenches else np.zeros(6)
            work.append(max(0.0, float(total @ displacement)))
        return np.array(work)


def _most_in_a_window(work: np.ndarray, window_ticks: int) -> float:
    """The largest sum of `work` over any `window_ticks` consecutive ticks."""
    sums = np.convolve(work, np.ones(window_ticks), mode="valid")
    return float(sums.max()) if sums.size else float(work.sum())


def test_sixteen_sessions_at_their_limits_are_held_to_the_robots_force_bound() -> None:
    """16 sessions of 200 N and 50 N·m each, all one way: the sum is scaled to 140 N and
    30 N·m, every session by the same factor, and the scaled ticks are counted."""
    table = SessionTable(ROBOT, PERIOD_S, _bounds())
    grants = [table.open(STRONG, f"s{n}", 0.0) for n in range(MAX_OPEN_SESSIONS)]
    pushes = {g.session: (0.0, 200.0, 0.0, 0.0, 0.0, 50.0) for g in grants}
    mass = PointMass(table)
    mass.run(pushes, grants, 200)
    totals = mass.totals()
    assert np.linalg.norm(totals[:, :3], axis=1).max() <= 140.0 + 1e-9
    assert np.linalg.norm(totals[:, 3:], axis=1).max() <= 30.0 + 1e-9
    # The torque binds: 800 N·m to 30, and the 3200 N with it, to 120 N.
    assert np.linalg.norm(totals[-1, :3]) == pytest.approx(3200.0 * 30.0 / 800.0)
    last = [w for _i, w in mass.ticks[-1][0]]
    assert all(np.array_equal(w, last[0]) for w in last)  # one factor for all
    assert table.interaction(0.2).force_limited_ticks > 100


def test_sessions_that_cancel_are_not_scaled() -> None:
    """The bound is on the sum: two 200 N sessions pushing against each other are left as
    they are."""
    table = SessionTable(ROBOT, PERIOD_S, _bounds())
    grants = [table.open(STRONG, "", 0.0) for _ in range(2)]
    pushes = {
        grants[0].session: (0.0, 200.0, 0.0, 0, 0, 0),
        grants[1].session: (0, -200, 0, 0, 0, 0),
    }
    mass = PointMass(table)
    mass.run(pushes, grants, 50)
    assert [float(w[1]) for _i, w in mass.ticks[-1][0]] == [200.0, -200.0]
    assert table.interaction(0.05).force_limited_ticks == 0


def test_the_energy_in_every_window_stays_within_the_robots_budget() -> None:
    """16 sessions push a free mass for 10 s, the robot's budget 20 J per 2 s window: every
    2 s window holds at most 20 J (to the prediction's rounding), and the budget comes back as
    the window rolls: the sessions are bounded, not stopped."""
    table = SessionTable(ROBOT, PERIOD_S, _bounds(energy_window_s=2.0, energy_per_window_J=20.0))
    grants = [table.open(STRONG, "", 0.0) for _ in range(MAX_OPEN_SESSIONS)]
    mass = PointMass(table)
    mass.run({g.session: (0.0, 200.0, 0.0, 0, 0, 0) for g in grants}, grants, 10_000)
    work = mass.positive_work()
    assert _most_in_a_window(work, 2000) <= 20.0 + 1e-9
    assert work.sum() >= 4.5 * 20.0
    assert table.interaction(10.0).energy_limited_ticks > 0
    assert table.interaction(10.0).window_energy_J <= 20.0 + 1e-9


def test_each_identity_is_held_to_its_own_window_and_leaves_the_others_theirs() -> None:
    """Identity A with three sessions and B with one, 5 J each per 2 s window: neither gets
    more, and A's three sessions do not take B's share."""
    bounds = _bounds(
        energy_window_s=2.0, energy_per_window_J=20.0, identity_energy_per_window_J=5.0
    )
    table = SessionTable(ROBOT, PERIOD_S, bounds)
    grants = [table.open(STRONG, "a", 0.0, identity="alice") for _ in range(3)]
    grants.append(table.open(STRONG, "b", 0.0, identity="bob"))
    pushes = {g.session: (0.0, 100.0, 0.0, 0, 0, 0) for g in grants[:3]}
    pushes[grants[3].session] = (100.0, 0.0, 0.0, 0, 0, 0)
    mass = PointMass(table)
    mass.run(pushes, grants, 6000)
    for identity in ("alice", "bob"):
        work = mass.positive_work(identity)
        assert _most_in_a_window(work, 2000) <= 5.0 + 1e-9, identity
        assert work.sum() >= 2.5 * 5.0, identity  # each got its own, window after window
    status = table.interaction(6.0)
    assert status.identity_limited_ticks > 0
    assert set(status.identity_window_energy_J) == {"alice", "bob"}


def test_an_identitys_window_outlives_its_sessions() -> None:
    """Closing and reopening does not reset an identity's window: what its closed sessions
    did still counts."""
    bounds = _bounds(
        energy_window_s=2.0, energy_per_window_J=20.0, identity_energy_per_window_J=5.0
    )
    table = SessionTable(ROBOT, PERIOD_S, bounds)
    mass = PointMass(table)
    for _ in range(4):
        grant = table.open(STRONG, "", mass_time(mass), identity="mallory")
        mass.run({grant.session: (0.0, 200.0, 0.0, 0, 0, 0)}, [grant], 300)
        table.close(grant.session, grant.key)
    assert _most_in_a_window(mass.positive_work(), 2000) <= 5.0 + 1e-9


def mass_time(mass: PointMass) -> float:
    return len(mass.ticks) * PERIOD_S


def _alice_against_bob(table: SessionTable) -> tuple[np.ndarray, np.ndarray, PortMotion]:
    """Alice pushes along a motion that Bob's larger push opposes, with 0.99 J of her 1 J
    window spent: her applied wrench, the sum, and the tick's motion."""
    alice = table.open(STRONG, "", 0.0, identity="alice")
    bob = table.open(STRONG, "", 0.0, identity="bob")
    motion = PortMotion(
        np.array([0.0, 2e-3, 0, 0, 0, 0]),  # moving along +y at 2 m/s
        np.eye(6) * 0.5 * PERIOD_S**2 / 0.05,  # a light mass: a large response
    )
    spent = (table.owned(alice.session, alice.key), np.array([0, 100.0, 0, 0, 0, 0]))
    table.account([spent], np.array([0, 0.0099, 0, 0, 0, 0]), 0.5)
    table.receive(alice.session, _message(alice, 1, (0.0, 100.0, 0, 0, 0, 0)), 0.45)
    table.receive(bob.session, _message(bob, 1, (0.0, -140.0, 0, 0, 0, 0)), 0.45)
    applied = {s.identity: w for s, w in table.wrenches(0.5, motion)}
    return applied["alice"], applied["alice"] + applied["bob"], motion


def _most_alice_can_do(alice: np.ndarray, total: np.ndarray, motion: PortMotion) -> float:
    """Alice's predicted work when the loop scales every wrench down by c ∈ [0, 1]."""
    free, response = motion
    return max(float(c * alice @ (free + c * response @ total)) for c in np.linspace(0, 1, 101))


_CUT_BOUNDS = _bounds(
    energy_window_s=1.0, energy_per_window_J=1e3, identity_energy_per_window_J=1.0
)


def test_an_identity_is_cut_where_a_later_scaling_could_raise_its_work() -> None:
    """Her work is not convex in a common scale, and the loop may still scale every wrench
    down by its torque headroom: at the edge of her window her wrench is cut, so that no
    later scale takes her past it."""
    alice, total, motion = _alice_against_bob(SessionTable(ROBOT, PERIOD_S, _CUT_BOUNDS))
    assert _most_alice_can_do(alice, total, motion) <= 0.01 + 1e-12


def test_without_the_cut_a_scale_down_would_take_her_past_her_window(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The negative control: her share alone fits at c = 1, and a scale down exceeds it."""
    monkeypatch.setattr(SessionBounds, "_cut_the_unbounded", lambda *_args: False)
    alice, total, motion = _alice_against_bob(SessionTable(ROBOT, PERIOD_S, _CUT_BOUNDS))
    free, response = motion
    assert float(alice @ (free + response @ total)) <= 0.01 + 1e-12
    assert _most_alice_can_do(alice, total, motion) > 0.0105


@given(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3))
def test_worst_work_is_the_most_any_scale_down_gives(quadratic: float, linear: float) -> None:
    worst = worst_work(quadratic, linear)
    scales = np.linspace(0.0, 1.0, 1001)
    assert worst >= float(np.max(quadratic * scales**2 + linear * scales)) - 1e-9
    assert worst <= max(
        0.0, quadratic + linear, -(linear**2) / (4 * quadratic) if quadratic < 0 else 0
    )


def test_a_rolling_window_forgets_what_left_it() -> None:
    window = RollingEnergy(window_ticks=3)
    for tick, work in enumerate((1.0, -5.0, 2.0, 4.0)):
        window.book(tick, work)
    assert window.used_J(3) == 6.0  # ticks 1 … 2 before tick 3 (tick 3 itself is booked too)
    assert window.used_J(4) == 6.0  # ticks 2, 3
    assert window.used_J(6) == 0.0 and window.empty


def test_the_operators_slot_is_kept_from_everyone_else() -> None:
    """Anyone may fill the robot but for the operator's slot; the dashboard's teleop (the
    operator) still opens, and the operator lists and revokes the others' sessions."""
    table = SessionTable(ROBOT, PERIOD_S, _bounds())
    others = MAX_OPEN_SESSIONS - OPERATOR_SLOTS
    grants = [table.open(SessionLimits(), "p", 0.0, identity="perturber") for _ in range(others)]
    with pytest.raises(SessionRefusedError, match="1 more kept for the operator") as refused:
        table.open(SessionLimits(), "late", 0.0, identity="perturber")
    assert refused.value.reason == "session_cap"
    table.open(SessionLimits(), "dashboard", 0.0, identity=OPERATOR_IDENTITY)
    entries = table.entries(0.0)
    assert len(entries) == MAX_OPEN_SESSIONS
    assert {e.status.identity for e in entries} == {"perturber", OPERATOR_IDENTITY}
    assert table.revoke(grants[0].session) == "'p'"
    with pytest.raises(SessionRefusedError, match="no open session") as unknown:
        table.revoke(grants[0].session)
    assert unknown.value.reason == "unknown_session"
    table.open(SessionLimits(), "p", 0.0, identity="perturber")  # the revoked one's slot


def test_opening_is_rate_limited_per_identity() -> None:
    table = SessionTable(ROBOT, PERIOD_S, _bounds(session_opens_per_minute=12.0))
    for _ in range(12):
        grant = table.open(SessionLimits(), "", 0.0, identity="perturber")
        table.close(grant.session, grant.key)
    with pytest.raises(
        SessionRefusedError, match=r"at most 12 a minute\); try again in 5 s"
    ) as err:
        table.open(SessionLimits(), "", 0.0, identity="perturber")
    assert err.value.reason == "rate_limited"
    table.open(SessionLimits(), "", 0.0, identity="rest")  # another identity's own bucket
    table.open(SessionLimits(), "", 5.0, identity="perturber")  # one more every 5 s
    for _ in range(20):
        table.open(SessionLimits(), "", 5.0, identity=OPERATOR_IDENTITY)
        table.revoke(table.entries(5.0)[-1].session)


def test_a_made_up_identity_per_open_costs_bounded_memory() -> None:
    """On an unauthenticated bench anyone may claim any identity: the buckets kept are
    bounded, full ones forgotten first."""
    rate = OpenRate(per_minute=2.0, max_identities=8)
    assert all(rate.take(f"who{n}", 0.0) is None for n in range(8))
    assert rate.take("who8", 0.0) is not None  # every bucket is in use: wait a turn
    assert rate.take("who9", 60.0) is None  # full again by now, and forgotten


def test_a_lifetime_above_the_robots_is_cut_to_it() -> None:
    table = SessionTable(ROBOT, PERIOD_S, _bounds(max_session_ttl_s=60.0))
    grant = table.open(SessionLimits(ttl_s=3600.0), "", 0.0, identity="perturber")
    assert grant.limits.ttl_s == 60.0 and grant.expires_in_s == 60.0
    assert table.expire(60.0) == ["(unlabelled)"]


def test_bounds_may_be_lowered_never_raised() -> None:
    bounds = IIWA14.interaction
    assert bounds.lowered(max_force_N=50.0).max_force_N == 50.0
    with pytest.raises(ValueError, match="may only be lowered, to at most 140"):
        bounds.lowered(max_force_N=141.0)
    # A shorter window keeps the energy rate: 2 s windows get a fifth of 10 s's budget.
    short = bounds.lowered(energy_window_s=2.0)
    assert (short.energy_per_window_J, short.identity_energy_per_window_J) == (40.0, 20.0)
    with pytest.raises(ValueError, match="over 5 windows"):
        bounds.lowered(energy_window_s=2.0, energy_per_window_J=41.0)
    with pytest.raises(ValueError, match="no bound 'speed'"):
        bounds.lowered(speed=1.0)
