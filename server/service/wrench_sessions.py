"""Perturbation sessions: remote "virtual human" forces, each with its own limits.

Owned by the control loop; Zenoh callbacks only queue raw messages for it. Per session:

- a message is rejected (and counted) when it does not decode, is not finite, or exceeds the
  session's force limit; the previous force then stays in effect;
- the watchdog: with no message for `SILENCE_S`, the force ramps to zero over `RAMP_S`;
- the energy budget: once the positive work of the session's force reaches the budget, its
  force ramps to zero and further messages are ignored;
- the session closes itself after its TTL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pds.protocol.commands import SessionLimits, SessionStatus
from pds.protocol.state_wire import WireError, decode_wrench

FloatArray = NDArray[np.float64]

SILENCE_S = 0.1
"""No message for this long [s] and the session's force starts ramping to zero."""
RAMP_S = 0.03
"""Duration of that ramp [s]."""


@dataclass
class WrenchSession:
    """One session's state, in controller time [s]."""

    name: str
    limits: SessionLimits
    opened_s: float
    last_message_s: float
    wrench: FloatArray = field(default_factory=lambda: np.zeros(6))
    messages: int = 0
    rejected: int = 0
    work_J: float = 0.0
    last_sequence: int = -1
    exhausted_s: float | None = None

    def scale(self, now_s: float) -> float:
        """Share of the last accepted wrench still applied at `now_s` (1 → 0 ramps)."""
        start = self.last_message_s + SILENCE_S
        if self.exhausted_s is not None:
            start = min(start, self.exhausted_s)
        if now_s <= start:
            return 1.0
        return max(0.0, 1.0 - (now_s - start) / RAMP_S)

    def status(self, now_s: float) -> SessionStatus:
        scale = self.scale(now_s)
        state = (
            "exhausted"
            if self.exhausted_s is not None
            else ("active" if scale == 1.0 else "silent")
        )
        return SessionStatus(
            session=self.name,
            limits=self.limits,
            messages=self.messages,
            rejected=self.rejected,
            work_J=self.work_J,
            force_N=[float(v) for v in scale * self.wrench[:3]],
            state=state,
            expires_in_s=max(0.0, self.opened_s + self.limits.ttl_s - now_s),
        )


class SessionTable:
    """All open sessions of one robot."""

    def __init__(self) -> None:
        self._sessions: dict[str, WrenchSession] = {}
        self.rejected_total = 0

    def __contains__(self, name: str) -> bool:
        return name in self._sessions

    def open(self, name: str, limits: SessionLimits, now_s: float) -> None:
        """Open (or re-open with new limits, keeping nothing) a session."""
        self._sessions[name] = WrenchSession(name, limits, opened_s=now_s, last_message_s=now_s)

    def close(self, name: str) -> bool:
        """Close a session; False if there was none. Its force stops at once."""
        return self._sessions.pop(name, None) is not None

    def receive(self, name: str, payload: bytes, now_s: float) -> str | None:
        """Take one wrench message; the reason if it was rejected, else None."""
        session = self._sessions.get(name)
        if session is None:
            self.rejected_total += 1
            return f"no open session {name!r}"
        try:
            sequence, values = decode_wrench(payload)
        except WireError as err:
            return self._reject(session, str(err))
        if session.exhausted_s is not None:
            return self._reject(session, "energy budget spent")
        if sequence <= session.last_sequence:
            return self._reject(session, f"sequence {sequence} not after {session.last_sequence}")
        force = math.sqrt(values[0] ** 2 + values[1] ** 2 + values[2] ** 2)
        if force > session.limits.max_force_N:
            return self._reject(
                session, f"force {force:.1f} N above the limit {session.limits.max_force_N:g} N"
            )
        session.wrench = np.array(values)
        session.last_sequence = sequence
        session.last_message_s = now_s
        session.messages += 1
        return None

    def _reject(self, session: WrenchSession, reason: str) -> str:
        session.rejected += 1
        self.rejected_total += 1
        return reason

    def wrenches(self, now_s: float) -> list[tuple[WrenchSession, FloatArray]]:
        """Each session's wrench to apply now, after expiry, watchdog and budget."""
        expired = [
            name for name, s in self._sessions.items() if now_s >= s.opened_s + s.limits.ttl_s
        ]
        for name in expired:
            del self._sessions[name]
        return [(s, s.scale(now_s) * s.wrench) for s in self._sessions.values()]

    def account(
        self,
        applied: list[tuple[WrenchSession, FloatArray]],
        twist_displacement: FloatArray,
        now_s: float,
    ) -> list[str]:
        """Add each session's work over the last period (wrench · J Δq); names now exhausted."""
        exhausted = []
        for session, wrench in applied:
            work = float(wrench @ twist_displacement)
            if work > 0.0:
                session.work_J += work
            if session.exhausted_s is None and session.work_J >= session.limits.energy_budget_J:
                session.exhausted_s = now_s
                exhausted.append(session.name)
        return exhausted

    def statuses(self, now_s: float) -> list[SessionStatus]:
        return [s.status(now_s) for s in self._sessions.values()]
