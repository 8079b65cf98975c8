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
        self._share_budgets(sessions, applied, free, response)
        budgeted = [w.copy() for w in applied]
        self._share_identities(sessions, applied, free, response, tick)
        force_limited |= self._bound_robot(applied, free, response, tick)
        force_limited |= self._cut_the_unbounded(sessions, applied, free, response, tick)
        self.force_limited_ticks += force_limited
        for session, before, after in zip(sessions, budgeted, applied, strict=True):
            # A budget share is the session's last tick only if nothing cut it further:
            # otherwise the tick spends less than what is left, and the next one goes on.
            if 0.0 < session.last_share < 1.0 and not np.array_equal(before, after):
                session.last_share = 1.0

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
        applied: list[FloatArray],
        free: FloatArray,
        response: FloatArray,
    ) -> None:
        """Each session's wrench scaled to its budget and (enforce) its passivity margin."""
        everything = free + response @ np.sum(applied, axis=0)
        for index, session in enumerate(sessions):
            wrench = applied[index]
            if not wrench.any():
                continue
            own = response @ wrench
            own_work = float(wrench @ own)
            other_work = float(wrench @ (everything - own))
            share = budget_scale(own_work, other_work, session.remaining_J)
            session.last_share = share
            if session.limits.passivity == "enforce":
                passive_share = budget_scale(own_work, other_work, session.margin_J)
                if passive_share < share:
                    share = passive_share
                    session.interventions += 1
            if share < 1.0:
                applied[index] = share * wrench

    def _share_identities(
        self,
        sessions: list[WrenchSession],
        applied: list[FloatArray],
        free: FloatArray,
        response: FloatArray,
        tick: int,
    ) -> None:
        """Each identity's sessions scaled together to what its window has left."""
        everything = free + response @ np.sum(applied, axis=0)
        limited = False
        for identity, members in _by_identity(sessions).items():
            group = np.sum([applied[i] for i in members], axis=0)
            if not group.any():
                continue
            own = response @ group
            share = budget_scale(
                float(group @ own),
                float(group @ (everything - own)),
                self._identity_remaining_J(identity, tick),
            )
            if share < 1.0:
                limited = True
                for i in members:
                    applied[i] = share * applied[i]
        self.identity_limited_ticks += limited

    def _bound_force(self, applied: list[FloatArray], total: FloatArray | None = None) -> bool:
        """Every session scaled by one factor so that the sum (`total`, if known) is within
        the force and torque bounds; whether it had to be."""
        if total is None:
            total = np.sum(applied, axis=0)
        bounds = self.bounds
        fx, fy, fz, tx, ty, tz = total.tolist()
        force = math.hypot(fx, fy, fz)
        torque = math.hypot(tx, ty, tz)
        share = min(1.0, bounds.max_force_N / force if force > 0.0 else 1.0)
        share = min(share, bounds.max_torque_Nm / torque if torque > 0.0 else 1.0)
        if share >= 1.0:
            return False
        for i, wrench in enumerate(applied):
            applied[i] = share * wrench
        return True

    def _bound_robot(
        self, applied: list[FloatArray], free: FloatArray, response: FloatArray, tick: int
    ) -> bool:
        """Every session scaled by one factor: the sum within the force and torque bounds
        (which sessions cut since may have left), and its predicted work within what the
        robot's window has left; whether the force bound acted."""
        force_limited = self._bound_force(applied)
        total = np.sum(applied, axis=0)
        remaining = self.bounds.energy_per_window_J - self._robot_energy.used_J(tick)
        share = budget_scale(float(total @ (response @ total)), float(total @ free), remaining)
        if share < 1.0:
            self.energy_limited_ticks += 1
            for i, wrench in enumerate(applied):
                applied[i] = share * wrench
        return force_limited

    def _cut_the_unbounded(
        self,
        sessions: list[WrenchSession],
        applied: list[FloatArray],
        free: FloatArray,
        response: FloatArray,
        tick: int,
    ) -> bool:
        """Zero the wrench of a session, or of an identity's sessions, that could still exceed
        its budget, margin or window once the loop scales every wrench down by its torque
        headroom (`worst_work`): rare, as it takes other sessions pushing against it; then
        bound the robot again. Whether the force bound acted then."""
        force_limited = False
        for _ in range(len(sessions) + 1):
            displaced = response @ np.sum(applied, axis=0)
            cut = False
            for index, session in enumerate(sessions):
                wrench = applied[index]
                if not wrench.any():
                    continue
                worst = worst_work(float(wrench @ displaced), float(wrench @ free))
                budget = session.remaining_J
                margin = session.margin_J if session.limits.passivity == "enforce" else budget
                # Against what may still be delivered: a wrench that absorbs energy (a margin
                # gone below zero by a prediction's error) delivers none when scaled down.
                if worst > max(min(budget, margin), 0.0) + BOUND_SLACK_J:
                    applied[index] = np.zeros(6)
                    if budget <= margin:
                        session.last_share = 0.0  # the budget's last tick: it is spent
                    cut = True
            for identity, members in _by_identity(sessions).items():
                group = np.sum([applied[i] for i in members], axis=0)
                worst = worst_work(float(group @ displaced), float(group @ free))
                allowed = max(self._identity_remaining_J(identity, tick), 0.0)
                if group.any() and worst > allowed + BOUND_SLACK_J:
                    for i in members:
                        applied[i] = np.zeros(6)
                    cut = True
            if not cut:
                break
            force_limited |= self._bound_robot(applied, free, response, tick)
        return force_limited

    def book(
        self,
        applied: list[tuple[WrenchSession, FloatArray]],
        twist_displacement: FloatArray,
        tick: int,
        open_sessions: Collection[WrenchSession],
    ) -> None:
        """Book the positive work of the summed wrench, and of each identity's, over tick
        `tick` in the windows; forget the windows of identities with none of the
        `open_sessions` and nothing in them."""
        identities: dict[str, float] = {}
        total = 0.0
        for session, wrench in applied:
            work = float(wrench @ twist_displacement)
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


def _by_identity(sessions: list[WrenchSession]) -> dict[str, list[int]]:
    """The indices of `sessions` by identity."""
    groups: dict[str, list[int]] = {}
    for index, session in enumerate(sessions):
        groups.setdefault(session.identity, []).append(index)
    return groups
