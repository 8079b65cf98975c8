"""One perturbation session's state (`WrenchSession`), the predicted motion its budgets use
(`PortMotion`), and the refusal of a session request, in controller time; the table of a
robot's sessions is `wrench_sessions.SessionTable`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from pds.protocol.commands import SessionLimits, SessionStatus
from pds.protocol.state_wire import WrenchSigner
from pds.server.service.teleop_slave import TeleopSlave

FloatArray = NDArray[np.float64]

SILENCE_S = 0.1
"""No message for this long [s] and the session's wrench starts ramping to zero."""
RAMP_S = 0.03
"""Duration of that ramp [s]."""
RAMP_IN_S = 0.03
"""A session's wrench ramps in over this long [s] from its first message, and after a
silence: no session's force arrives as a step."""
EXHAUSTED_J = 1e-9
"""A budget with less than this left is spent [J]."""


class SessionRefusedError(ValueError):
    """A session request refused; `reason` labels it for counters, `str(err)` says why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


class PortMotion(NamedTuple):
    """How the end effector is predicted to move over the coming tick, for the budgets.

    With the wrench W applied over the tick, its twist displacement J Δq is predicted as
    `free_displacement + response @ W`.

    Attributes:
        free_displacement: J (q̇ dt + ½ q̈ dt²) with the acceleration measured over the last tick,
            minus the part of it that the last tick's wrench caused, shape (6,) [m, rad].
        response: ½ dt² J M⁻¹ Jᵀ, the displacement a wrench held over the tick adds,
            shape (6, 6) [m/N, rad/(N m)].
    """

    free_displacement: FloatArray
    response: FloatArray


@dataclass
class WrenchSession:
    """One session's state, in controller time [s]."""

    session_id: str
    key: str
    label: str
    identity: str
    limits: SessionLimits
    signer: WrenchSigner
    opened_s: float
    last_message_s: float
    wrench: FloatArray = field(default_factory=lambda: np.zeros(6))
    pushing: bool = False
    """Whether `wrench` is not zero (kept by whoever sets it: the tick tests it first)."""
    messages: int = 0
    rejected: int = 0
    work_J: float = 0.0
    last_sequence: int = -1
    exhausted_s: float | None = None
    ramp_from_s: float | None = None
    """When the ramp-in began (None: no message yet)."""
    last_share: float = 1.0
    """The share of its wrench the budget let through this tick: below 1, the tick spends the
    budget's last, and the session is exhausted after it."""
    energy_in_J: float = 0.0
    """E_in: the energy the client reports its side has put in so far (two-port) [J]."""
    delivered_J: float = 0.0
    """E_out: net work of the session's wrench on the robot [J]."""
    interventions: int = 0
    """Ticks in which the passivity controller scaled the wrench down."""
    teleop: TeleopSlave | None = None
    """A teleoperation session's slave end."""
    reported_interventions: int = 0
    reported_at_s: float = -math.inf
    reported_active: bool = False

    @property
    def two_port(self) -> bool:
        """Whether the session's client reports its input energy (passivity observe/enforce)."""
        return self.limits.passivity != "off"

    @property
    def margin_J(self) -> float:
        """E_in − E_out: what the session may still deliver (below 0: energy was made) [J]."""
        return self.energy_in_J - self.delivered_J

    @property
    def public_name(self) -> str:
        """How events name the session: its label (its id is for its owner only)."""
        return repr(self.label) if self.label else "(unlabelled)"

    @property
    def remaining_J(self) -> float:
        return max(0.0, self.limits.energy_budget_J - self.work_J)

    def watchdog(self, now_s: float) -> float:
        """Share of the last accepted wrench the watchdog still lets through at `now_s`."""
        if self.exhausted_s is not None:
            return 0.0
        start = self.last_message_s + SILENCE_S
        if now_s <= start:
            return 1.0
        return max(0.0, 1.0 - (now_s - start) / RAMP_S)

    def scale(self, now_s: float) -> float:
        """Share of the last accepted wrench applied at `now_s`: the watchdog's, and the ramp-in's
        after a first message or a silence."""
        share = self.watchdog(now_s)
        if self.ramp_from_s is not None and share > 0.0:
            share = min(share, (now_s - self.ramp_from_s) / RAMP_IN_S)
        return max(0.0, share)

    def accepted(self, now_s: float) -> None:
        """A message was taken at `now_s`: the watchdog restarts, and a ramp-in begins from
        what was applied if the session had no message yet or had fallen silent."""
        if self.ramp_from_s is None:
            self.ramp_from_s = now_s
        else:
            applied = self.scale(now_s)
            if applied < 1.0:
                self.ramp_from_s = now_s - applied * RAMP_IN_S
        self.last_message_s = now_s
        self.messages += 1

    def status(self, now_s: float, applied: FloatArray | None = None) -> SessionStatus:
        teleop = self.teleop
        wrench = self.scale(now_s) * self.wrench if applied is None else applied
        state = (
            "exhausted"
            if self.exhausted_s is not None
            else ("active" if self.watchdog(now_s) == 1.0 else "silent")
        )
        return SessionStatus(
            label=self.label,
            identity=self.identity,
            limits=self.limits,
            messages=self.messages,
            rejected=self.rejected,
            work_J=self.work_J,
            remaining_J=self.remaining_J,
            force_N=[float(v) for v in wrench[:3]],
            torque_Nm=[float(v) for v in wrench[3:]],
            state=state,
            expires_in_s=max(0.0, self.opened_s + self.limits.ttl_s - now_s),
            energy_in_J=self.energy_in_J,
            delivered_J=self.delivered_J,
            passivity_margin_J=self.margin_J,
            passivity_interventions=self.interventions,
            teleop=None if teleop is None else teleop.status(),
        )
