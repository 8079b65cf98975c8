"""The robot's bounds over all its perturbation sessions together (`InteractionBounds`): the
energy its sessions may inject in any rolling window, per robot and per identity, the rate at
which an identity may open sessions, and the work a tick's wrenches are predicted to do.

Guarantees (docs/security.md, "Bounds per robot"), for the wrenches the sessions apply, W_k
over tick k, and the end effector's twist displacement Δx_k over it:

    ‖Σ_s F_s,k‖ ≤ F_max,   ‖Σ_s T_s,k‖ ≤ T_max                             every tick
    Σ_{k in any N consecutive ticks} max(0, W_k·Δx_k) ≤ E_robot             (N = window / dt)
    the same for the sum of one identity's sessions, ≤ E_identity

The force bounds are exact. The energy bounds hold to the accuracy of the tick's predicted
motion (`PortMotion`): each tick's wrenches are scaled so that their predicted work fits in
what the window has left, and what is booked is the work measured after the tick.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Collection

import numpy as np
from numpy.typing import NDArray

from pds.protocol.commands import InteractionStatus
from pds.protocol.keys import OPERATOR_IDENTITY
from pds.protocol.robots import InteractionBounds
from pds.server.service.wrench_session import (
    FloatArray,
    PortMotion,
    SessionRefusedError,
    WrenchSession,
)

MAX_OPEN_SESSIONS = 16
"""Sessions open at once per robot; more are refused."""
OPERATOR_SLOTS = 1
"""Of those, kept for the operator identity (the dashboard's teleop, the API's own tools): no
other identity can lock the operator out."""
BOUND_SLACK_J = 1e-12
"""Rounding allowed on a predicted work against its budget [J]."""


class RollingEnergy:
    """Positive work booked tick by tick, summed over the last `window_ticks` ticks."""

    def __init__(self, window_ticks: int) -> None:
        if window_ticks < 1:
            raise ValueError(f"a rolling window needs at least one tick, got {window_ticks}")
        self.window_ticks = window_ticks
        self._entries: deque[tuple[int, float]] = deque()
        self._sum_J = 0.0

    def book(self, tick: int, work_J: float) -> None:
        """Book the work done over tick `tick` (only its positive part counts) [J]."""
        if work_J > 0.0:
            self._entries.append((tick, work_J))
            self._sum_J += work_J

    def used_J(self, tick: int) -> float:
        """What the window ending with tick `tick` already holds from the ticks before it:
        the work booked for ticks tick − N + 1 … tick − 1 [J]."""
        entries = self._entries
        oldest = tick - self.window_ticks + 1
        while entries and entries[0][0] < oldest:
            self._sum_J -= entries.popleft()[1]
        if not entries:
            self._sum_J = 0.0  # what rounding left of the subtractions
        return max(0.0, self._sum_J)

    @property
    def empty(self) -> bool:
        return not self._entries


class OpenRate:
    """A token bucket per identity: `per_minute` opens, refilled at that rate.

    At most `max_identities` are tracked: a full bucket carries no information and is
    forgotten first, so identities made up on an unauthenticated bench cost bounded memory.
    """

    def __init__(self, per_minute: float, max_identities: int = 256) -> None:
        self.capacity = per_minute
        self._refill_per_s = per_minute / 60.0
        self._max = max_identities
        self._buckets: dict[str, tuple[float, float]] = {}

    def _level(self, identity: str, now_s: float) -> float:
        tokens, since_s = self._buckets.get(identity, (self.capacity, now_s))
        return min(self.capacity, tokens + (now_s - since_s) * self._refill_per_s)

    def take(self, identity: str, now_s: float) -> float | None:
        """Take one open for `identity`: None if it may, else how long until it may [s]."""
        level = self._level(identity, now_s)
        if level < 1.0:
            return (1.0 - level) / self._refill_per_s
        if identity not in self._buckets and len(self._buckets) >= self._max:
            self._forget_full(now_s)
            if len(self._buckets) >= self._max:
                return 60.0 / self.capacity  # every tracked identity is opening: wait a turn
        self._buckets[identity] = (level - 1.0, now_s)
        return None

    def _forget_full(self, now_s: float) -> None:
        for identity in [i for i in self._buckets if self._level(i, now_s) >= self.capacity]:
            del self._buckets[identity]


def worst_work(quadratic: float, linear: float) -> float:
    """max over c ∈ [0, 1] of a c² + b c: the most a wrench predicted to do a + b at its full
    value can do when scaled down by any c afterwards (the loop's torque headroom, the robot's
    bounds) [J]. Convex (a ≥ 0): at c = 0 or 1; else possibly at the vertex −b/(2a)."""
    worst = max(0.0, quadratic + linear)
    if quadratic < 0.0 < linear < -2.0 * quadratic:
        worst = max(worst, -(linear**2) / (4.0 * quadratic))
    return worst


def worst_works(quadratic: FloatArray, linear: FloatArray) -> FloatArray:
    """`worst_work` of every pair at once."""
    worst = np.maximum(0.0, quadratic + linear)
    vertex = (quadratic < 0.0) & (linear > 0.0) & (linear < -2.0 * quadratic)
    if vertex.any():
        worst[vertex] = np.maximum(
            worst[vertex], -(linear[vertex] ** 2) / (4.0 * quadratic[vertex])
        )
    return worst


def budget_scales(
    own_work: FloatArray, other_work: FloatArray, remaining: FloatArray
) -> FloatArray:
    """`budget_scale` of every triple at once (an infinite `remaining`: 1)."""
    shares = np.ones_like(own_work)
    over = own_work + other_work > remaining
    if not over.any():
        return shares
    shares[over & (remaining <= 0.0)] = 0.0
    solve = over & (remaining > 0.0)
    c = remaining[solve]
    b = other_work[solve]
    root = np.sqrt(b**2 + 4.0 * own_work[solve] * c)
    shares[solve] = np.minimum(1.0, 2.0 * c / (b + root))
    return shares


def budget_scale(own_work_J: float, other_work_J: float, remaining_J: float) -> float:
    """The share σ ∈ [0, 1] of a wrench W to apply so that its predicted work fits in
    `remaining_J` [J].

    At share σ the work is σ² Wᵀ R W + σ W·d: the wrench's own displacement (R is positive
    semi-definite, so `own_work_J` ≥ 0) and the displacement everything else causes (d). The
    largest σ with that ≤ `remaining_J` is a root of the quadratic.
    """
    if own_work_J + other_work_J <= remaining_J:
        return 1.0
    if remaining_J <= 0.0:
        return 0.0
    # 2c / (b + √(b² + 4ac)): the root of aσ² + bσ − c, without cancellation.
    root = math.sqrt(other_work_J**2 + 4.0 * own_work_J * remaining_J)
    return min(1.0, 2.0 * remaining_J / (other_work_J + root))


class SessionBounds:
    """The robot's bounds over all its sessions (module docstring): the energy windows, the
    rate of opens, the tick's shares of the sessions' wrenches, and the counts of the ticks
    each bound acted on.

    Args:
        bounds: What all sessions together may do.
        period_s: The control period [s] (a window is a whole number of ticks).
    """

    def __init__(self, bounds: InteractionBounds, period_s: float) -> None:
        self.bounds = bounds
        self._window_ticks = max(1, round(bounds.energy_window_s / period_s))
        self._robot_energy = RollingEnergy(self._window_ticks)
        self._identity_energy: dict[str, RollingEnergy] = {}
        self._open_rate = OpenRate(bounds.session_opens_per_minute)
        self.force_limited_ticks = 0
        self.energy_limited_ticks = 0
        self.identity_limited_ticks = 0

    def admit(self, identity: str, sessions: Collection[WrenchSession], now_s: float) -> None:
        """Take one open for `identity` beside the open `sessions`; SessionRefusedError when
        the robot holds all it takes (the last kept for the operator) or the identity opens
        too fast (the operator is not limited)."""
        operator = identity == OPERATOR_IDENTITY
        others = sum(s.identity != OPERATOR_IDENTITY for s in sessions)
        if len(sessions) >= MAX_OPEN_SESSIONS or (
            not operator and others >= MAX_OPEN_SESSIONS - OPERATOR_SLOTS
        ):
            kept = "" if operator else f" ({OPERATOR_SLOTS} more kept for the operator)"
            raise SessionRefusedError(
                "session_cap",
                f"{len(sessions)} sessions are open, the most this robot takes{kept}; "
                "close one first, let one expire, or ask the operator to revoke one",
            )
        if not operator:
            wait = self._open_rate.take(identity, now_s)
            if wait is not None:
                raise SessionRefusedError(
                    "rate_limited",
                    f"identity {identity!r} opens sessions too fast (at most "
                    f"{self.bounds.session_opens_per_minute:g} a minute); try again in "
                    f"{math.ceil(wait)} s",
                )

    def share(
        self,
        sessions: list[WrenchSession],
        applied: list[FloatArray],
        motion: PortMotion | None,
        tick: int,
    ) -> None:
        """Scale the `sessions`' wrenches for tick `tick` in place (`applied`, after the
        watchdog and the ramp-in): each to its budget and its passivity margin, each
        identity's to what its window has left and all of them to the robot's, the sum within
        the force and torque bounds. `motion` predicts the tick's displacement (None: the first
        tick, the arm starts at rest and no work is predicted). A session's `last_share` below
        1 says its budget took its last this tick."""
        if motion is None:
            free, response = np.zeros(6), np.zeros((6, 6))
        else:
            free, response = motion
        # The force bound first: the budgets then see the wrenches the robot can take.
        total = applied[0] if len(applied) == 1 else np.sum(applied, axis=0)
        force_limited = self._bound_force(applied, total)
        if self._far_from_every_budget(sessions, applied, free, response, tick):
            self.force_limited_ticks += force_limited
            return
        # The rest on all sessions at once: one row of `wrenches` per session (a tick's cost
        # must not grow with a Python loop per session and stage: 16 sessions at their bounds
        # is what an attacker brings).
        wrenches = np.array(applied)
        budgets = np.array([session.remaining_J for session in sessions])
        margins = np.array(
            [
                session.margin_J if session.limits.passivity == "enforce" else math.inf
                for session in sessions
            ]
        )
        groups, members = _identity_groups(sessions)
        group_remaining = np.array(
            [self._identity_remaining_J(identity, tick) for identity in groups]
        )
        budget_shares = self._share_budgets(sessions, wrenches, budgets, margins, free, response)
        budgeted = wrenches.copy()
        self.identity_limited_ticks += self._share_identities(
            wrenches, members, len(groups), group_remaining, free, response
        )
        force_limited |= self._bound_robot(wrenches, free, response, tick)
        force_limited |= self._cut_the_unbounded(
            sessions,
            wrenches,
            budgets,
            margins,
            members,
            len(groups),
            group_remaining,
            free,
            response,
            tick,
        )
        self.force_limited_ticks += force_limited
        changed = np.any(budgeted != wrenches, axis=1)
        for index, session in enumerate(sessions):
            applied[index] = wrenches[index]
            share = budget_shares[index]
            # A budget share is the session's last tick only if nothing cut it further:
            # otherwise the tick spends less than what is left, and the next one goes on.
            if session.last_share != 0.0:
                session.last_share = 1.0 if changed[index] else float(share)

    def _far_from_every_budget(
        self,
        sessions: list[WrenchSession],
        applied: list[FloatArray],
        free: FloatArray,
        response: FloatArray,
        tick: int,
    ) -> bool:
        """Whether no wrench can reach any budget, margin or window this tick, however the
        loop scales it down: then nothing needs scaling (the usual tick, far from every
        bound). Each wrench W's work at any scale c ∈ [0, 1] is at most ‖W‖ (‖d‖ + ‖R‖ ‖ΣW‖),
        with ‖R‖ ≤ its Frobenius norm."""
        total = applied[0] if len(applied) == 1 else np.sum(applied, axis=0)
        size = math.sqrt(float(total @ total))
        reach = math.sqrt(float(free @ free)) + math.sqrt(float(np.vdot(response, response))) * size
        remaining = self.bounds.energy_per_window_J - self._robot_energy.used_J(tick)
        if size * reach > remaining:
            return False
        if len(applied) == 1:
            session = sessions[0]
            allowed = session.remaining_J
            if session.limits.passivity == "enforce":
                allowed = min(allowed, session.margin_J)
            return size * reach <= min(allowed, self._identity_remaining_J(session.identity, tick))
        by_identity: dict[str, float] = {}
        for session, wrench in zip(sessions, applied, strict=True):
            most = math.sqrt(float(wrench @ wrench)) * reach
            allowed = session.remaining_J
            if session.limits.passivity == "enforce":
                allowed = min(allowed, session.margin_J)
            if most > allowed:
                return False
            by_identity[session.identity] = by_identity.get(session.identity, 0.0) + most
        return all(
            most <= self._identity_remaining_J(identity, tick)
            for identity, most in by_identity.items()
        )

    @staticmethod
    def _share_budgets(
        sessions: list[WrenchSession],
        wrenches: FloatArray,
        budgets: FloatArray,
        margins: FloatArray,
        free: FloatArray,
        response: FloatArray,
    ) -> FloatArray:
        """Each session's wrench scaled to its budget and (enforce) its passivity margin, in
        place; the budgets' shares (an enforcing session's interventions are counted)."""
        own = wrenches @ response  # R is symmetric: row i is (R W_i)ᵀ
        own_work = np.einsum("ij,ij->i", wrenches, own)
        everything = free + response @ wrenches.sum(axis=0)
        other_work = wrenches @ everything - own_work
        budget_shares = budget_scales(own_work, other_work, budgets)
        passive_shares = budget_scales(own_work, other_work, margins)
        for index in np.flatnonzero(passive_shares < budget_shares):
            sessions[index].interventions += 1
        wrenches *= np.minimum(budget_shares, passive_shares)[:, np.newaxis]
        return budget_shares

    @staticmethod
    def _share_identities(
        wrenches: FloatArray,
        members: NDArray[np.intp],
        groups: int,
        group_remaining: FloatArray,
        free: FloatArray,
        response: FloatArray,
    ) -> bool:
        """Each identity's sessions scaled together to what its window has left, in place;
        whether any was."""
        sums = _group_sums(wrenches, members, groups)
        own = sums @ response
        everything = free + response @ wrenches.sum(axis=0)
        own_work = np.einsum("ij,ij->i", sums, own)
        shares = budget_scales(own_work, sums @ everything - own_work, group_remaining)
        if np.all(shares >= 1.0):
            return False
        wrenches *= shares[members][:, np.newaxis]
        return True

    def _bound_force(self, applied: list[FloatArray], total: FloatArray | None = None) -> bool:
        """Every session scaled by one factor so that the sum (`total`, if known) is within
        the force and torque bounds; whether it had to be."""
        if total is None:
            total = np.sum(applied, axis=0)
        share = self._force_share(total)
        if share >= 1.0:
            return False
        for i, wrench in enumerate(applied):
            applied[i] = share * wrench
        return True

    def _force_share(self, total: FloatArray) -> float:
        """The share of `total` within the force and torque bounds."""
        bounds = self.bounds
        fx, fy, fz, tx, ty, tz = total.tolist()
        force = math.hypot(fx, fy, fz)
        torque = math.hypot(tx, ty, tz)
        share = min(1.0, bounds.max_force_N / force if force > 0.0 else 1.0)
        return min(share, bounds.max_torque_Nm / torque if torque > 0.0 else 1.0)

    def _bound_robot(
        self, wrenches: FloatArray, free: FloatArray, response: FloatArray, tick: int
    ) -> bool:
        """Every session scaled by one factor, in place: the sum within the force and torque
        bounds (which sessions cut since may have left), and its predicted work within what
        the robot's window has left; whether the force bound acted."""
        total = wrenches.sum(axis=0)
        share = self._force_share(total)
        force_limited = share < 1.0
        total = share * total
        remaining = self.bounds.energy_per_window_J - self._robot_energy.used_J(tick)
        energy_share = budget_scale(
            float(total @ (response @ total)), float(total @ free), remaining
        )
        if energy_share < 1.0:
            self.energy_limited_ticks += 1
            share *= energy_share
        if share < 1.0:
            wrenches *= share
        return force_limited

    def _cut_the_unbounded(
        self,
        sessions: list[WrenchSession],
        wrenches: FloatArray,
        budgets: FloatArray,
        margins: FloatArray,
        members: NDArray[np.intp],
        groups: int,
        group_remaining: FloatArray,
        free: FloatArray,
        response: FloatArray,
        tick: int,
    ) -> bool:
        """Zero the wrench of a session, or of an identity's sessions, that could still exceed
        its budget, margin or window once the loop scales every wrench down by its torque
        headroom (`worst_work`): rare, as it takes other sessions pushing against it; then
        bound the robot again. Whether the force bound acted then."""
        # Against what may still be delivered: a wrench that absorbs energy (a margin gone
        # below zero by a prediction's error) delivers none when scaled down.
        allowed = np.maximum(np.minimum(budgets, margins), 0.0) + BOUND_SLACK_J
        group_allowed = np.maximum(group_remaining, 0.0) + BOUND_SLACK_J
        force_limited = False
        for _ in range(len(sessions) + 1):
            displaced = response @ wrenches.sum(axis=0)
            over = worst_works(wrenches @ displaced, wrenches @ free) > allowed
            sums = _group_sums(wrenches, members, groups)
            over_groups = worst_works(sums @ displaced, sums @ free) > group_allowed
            over |= over_groups[members]
            if not over.any():
                break
            for index in np.flatnonzero(over):
                if budgets[index] <= margins[index] and not over_groups[members[index]]:
                    sessions[index].last_share = 0.0  # the budget's last tick: it is spent
            wrenches[over] = 0.0
            force_limited |= self._bound_robot(wrenches, free, response, tick)
        return force_limited

    def book(
        self,
        applied: list[tuple[WrenchSession, FloatArray]],
        works: list[float],
        tick: int,
        open_sessions: Collection[WrenchSession],
    ) -> None:
        """Book the positive work of the summed wrench, and of each identity's, over tick
        `tick` in the windows, from each applied wrench's work `works` [J]; forget the windows
        of identities with none of the `open_sessions` and nothing in them."""
        identities: dict[str, float] = {}
        total = 0.0
        for (session, _wrench), work in zip(applied, works, strict=True):
            total += work
            identities[session.identity] = identities.get(session.identity, 0.0) + work
        if total > 0.0:
            self._robot_energy.book(tick, total)
        for identity, work in identities.items():
            if work <= 0.0:
                continue
            window = self._identity_energy.get(identity)
            if window is None:
                window = self._identity_energy[identity] = RollingEnergy(self._window_ticks)
            window.book(tick, work)
        if len(self._identity_energy) > len(open_sessions):
            open_identities = {s.identity for s in open_sessions}
            for identity in list(self._identity_energy):
                window = self._identity_energy[identity]
                if identity not in open_identities and window.used_J(tick + 1) == 0.0:
                    del self._identity_energy[identity]

    def status(self, tick: int) -> InteractionStatus:
        """What the windows hold before tick `tick` (what it is checked against), and the
        counts."""
        bounds = self.bounds
        return InteractionStatus(
            max_force_N=bounds.max_force_N,
            max_torque_Nm=bounds.max_torque_Nm,
            energy_window_s=bounds.energy_window_s,
            energy_per_window_J=bounds.energy_per_window_J,
            identity_energy_per_window_J=bounds.identity_energy_per_window_J,
            session_opens_per_minute=bounds.session_opens_per_minute,
            max_session_ttl_s=bounds.max_session_ttl_s,
            window_energy_J=self._robot_energy.used_J(tick),
            identity_window_energy_J={
                identity: window.used_J(tick)
                for identity, window in sorted(self._identity_energy.items())
            },
            force_limited_ticks=self.force_limited_ticks,
            energy_limited_ticks=self.energy_limited_ticks,
            identity_limited_ticks=self.identity_limited_ticks,
        )

    def _identity_remaining_J(self, identity: str, tick: int) -> float:
        window = self._identity_energy.get(identity)
        used = 0.0 if window is None else window.used_J(tick)
        return self.bounds.identity_energy_per_window_J - used


def _identity_groups(sessions: list[WrenchSession]) -> tuple[list[str], NDArray[np.intp]]:
    """The identities of `sessions` (in order of first appearance), and each session's index
    among them."""
    index: dict[str, int] = {}
    members = [index.setdefault(session.identity, len(index)) for session in sessions]
    return list(index), np.array(members, dtype=np.intp)


def _group_sums(wrenches: FloatArray, members: NDArray[np.intp], groups: int) -> FloatArray:
    """The sum of each identity's wrenches, shape (groups, 6)."""
    sums = np.zeros((groups, 6))
    np.add.at(sums, members, wrenches)
    return sums
