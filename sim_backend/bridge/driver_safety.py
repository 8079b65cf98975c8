"""The driver's own safety, whatever arm it drives: its watchdog, its torque and torque-rate
limits, and the hold it falls back to (docs/bridge.md, "The driver's rules").

A driver calls `DriverSafety.offer` with each command it receives and `DriverSafety.torque`
once a period, and writes what `torque` returns. The rules, which no controller can override:

- **Order.** A command whose sequence is not newer than the last one taken is dropped (a late
  datagram overtaken by a newer one) and counted. A restarted controller's sequence starts
  again: the link says so (`follow_new_controller`), and its first command is newer.
- **Watchdog.** With no command for `watchdog_ms`, the driver holds: its own hold law (gravity
  compensation and joint damping on a simulated arm; damping only on an arm that compensates
  gravity itself). A command with the hold flag holds too, and so does a fault. A fresh command
  ends a watchdog hold: the controller saw the driver's `holding` flag and decides.
- **Limits.** The torque written is clipped to the torque limits, and moves by at most the
  torque-rate limit × period per period from the one written before — into a hold and out of
  it too, so a stall or a restart never makes a torque step.

Pure (numpy, no I/O and no clock of its own): the driver passes its clock in, so the rules are
tested without a network.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pds.protocol.bridge_wire import Command
from pds.sim_backend.backend import FloatArray

HoldLaw = Callable[[FloatArray, FloatArray], FloatArray]
"""The driver's hold torque at (q, q̇) [N·m]."""


@dataclass
class WatchdogTrip:
    """One time the watchdog fired.

    Attributes:
        time_ns: The driver's clock when it fired [ns].
        silence_ns: How long no command had come [ns] (≥ the watchdog).
        last_command: The sequence of the last command taken before it (0: none).
        silence_before_ns: The silence at the driver's period before it [ns] (< the watchdog:
            the watchdog fires on the first period past its limit; how far past is the driver's
            own lateness, which a loaded machine makes).
    """

    time_ns: int
    silence_ns: int
    last_command: int
    silence_before_ns: int


@dataclass
class SafetyCounters:
    """What the rules did, for the driver's report."""

    taken: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    clipped_torque: int = 0
    """Periods whose torque the torque limit clipped."""
    clipped_rate: int = 0
    """Periods whose torque change the rate limit clipped."""
    holding_periods: int = 0
    max_rate_Nm_per_s: float = 0.0
    """The largest |Δτ|/period written on any joint [N·m/s]."""
    trips: list[WatchdogTrip] = field(default_factory=list)


class DriverSafety:
    """The rules of the module docstring for one arm.

    Args:
        dof: Joints.
        period_s: The driver's period [s].
        watchdog_s: Hold after this long without a command [s].
        torque_limits: |τ| bound per joint [N·m].
        torque_rate_limits: |dτ/dt| bound per joint [N·m/s].
        hold_law: The driver's hold torque at (q, q̇).
    """

    def __init__(
        self,
        dof: int,
        period_s: float,
        watchdog_s: float,
        torque_limits: FloatArray,
        torque_rate_limits: FloatArray,
        hold_law: HoldLaw,
    ) -> None:
        self.dof = dof
        self.period_s = period_s
        self.watchdog_ns = round(watchdog_s * 1e9)
        self.torque_limits = np.asarray(torque_limits, dtype=np.float64)
        self._step_limits = np.asarray(torque_rate_limits, dtype=np.float64) * period_s
        self._hold_law = hold_law
        self.counters = SafetyCounters()
        self.holding = True
        """Holding now: no command taken yet, the watchdog fired, told to, or a fault."""
        self.fault = 0
        """The fault code the driver reports (0: none); a fault holds for good."""
        self._command: Command | None = None
        self._order_after = 0
        """Commands not newer than this sequence are dropped."""
        self._command_ns = 0
        self._silent = True
        self._silence_before_ns = 0
        self._started_ns: int | None = None
        self._written = np.zeros(dof)
        self._written_once = False

    @property
    def last_command(self) -> Command | None:
        """The newest command taken (None before the first)."""
        return self._command

    def offer(self, command: Command, now_ns: int) -> bool:
        """Take `command`, received at `now_ns`, unless it is out of order or for another arm;
        whether it was taken."""
        if command.torque.shape != (self.dof,):
            self.counters.dropped["wrong_joints"] += 1
            return False
        if command.sequence <= self._order_after:
            self.counters.dropped["out_of_order"] += 1
            return False
        self._command = command
        self._order_after = command.sequence
        self._command_ns = now_ns
        self.counters.taken += 1
        return True

    def follow_new_controller(self) -> None:
        """The link follows another controller boot (a restarted controller), whose command
        sequence starts again: order its commands afresh. The last command taken stays the
        one in force (the watchdog goes on timing it)."""
        self._order_after = 0

    def set_fault(self, code: int) -> None:
        """A fault (a power cut, a reflex): the driver holds from now on and reports `code`."""
        self.fault = code

    def torque(self, now_ns: int, q: FloatArray, dq: FloatArray) -> FloatArray:
        """The torque to write for the coming period, at the driver's clock `now_ns` and the
        arm's (q, q̇) (see the module docstring)."""
        if self._started_ns is None:
            self._started_ns = now_ns
        command = self._command
        since = self._command_ns if command is not None else self._started_ns
        silence = now_ns - since
        silent = command is None or silence >= self.watchdog_ns
        if silent and not self._silent and command is not None:
            trip = WatchdogTrip(now_ns, silence, command.sequence, self._silence_before_ns)
            self.counters.trips.append(trip)
        self._silent = silent
        self._silence_before_ns = silence
        # The first period holds whatever was offered: the arm needs its hold at once, and a
        # command has no written torque yet to be rate-limited from.
        first = not self._written_once
        self.holding = first or silent or self.fault != 0 or (command is not None and command.hold)
        counters = self.counters
        if self.holding:
            counters.holding_periods += 1
            target = self._hold_law(q, dq)
        else:
            assert command is not None
            target = command.torque
        limits = self.torque_limits
        bounded = np.clip(target, -limits, limits)
        if not np.array_equal(bounded, target):
            counters.clipped_torque += 1
        if self._written_once:
            previous = self._written
            step = np.clip(bounded - previous, -self._step_limits, self._step_limits)
            written = previous + step
            if not np.array_equal(written, bounded):
                counters.clipped_rate += 1
            rate = float(np.max(np.abs(step))) / self.period_s
            counters.max_rate_Nm_per_s = max(counters.max_rate_Nm_per_s, rate)
        else:
            # The first torque of a run: the hold law's at the arm's state (within the limits).
            written = bounded
            self._written_once = True
        self._written = written
        return written
