"""Perturbation sessions: remote "virtual human" wrenches, each a capability with its own limits.

Owned by the control loop; Zenoh callbacks only queue raw messages for it. Per session:

- it belongs to whoever opened it: the controller makes its id and a 256-bit key and returns
  them to the opener only. Closing or inspecting it takes the key; each wrench message carries
  an HMAC tag made with it (`state_wire.WrenchSigner`);
- a message is rejected (and counted) when its tag does not match, when it does not decode, is
  not finite, repeats or goes back in sequence, or exceeds the session's force or torque limit;
  the previous wrench then stays in effect;
- the watchdog: with no message for `SILENCE_S`, the wrench ramps to zero over `RAMP_S`;
- the energy budget is a hard bound, like a port tank: each tick the session's wrench is
  scaled so that the work it is predicted to do over the tick fits in what is left of the
  budget, and once the budget is spent it is zero at once;
- passivity over a delayed network (`SessionLimits.passivity`): a two-port client (a virtual
  spring from a hand, a teleoperation master) reports in each message the energy its own side
  has put in so far, E_in. The session's passivity observer keeps the net work its wrench has
  done on the robot, E_out (what the robot gave back counted negative), and its margin
  E_in − E_out. With `enforce`, the passivity controller scales the wrench each tick so that
  the work predicted over the tick fits in the margin, the same way as for the budget: the
  port delivers no more than the client put in, whatever the delay. E_in is the newest
  accepted message's, so a late or lost message leaves an older, smaller E_in: the controller
  is only more cautious. With `observe`, nothing is changed and the audit fails once the
  margin goes below its tolerance (the undefended case, to show and to diagnose it);
- the session closes itself after its TTL;
- a teleoperation session (`SessionLimits.teleop`) takes no wrench messages: its force is the
  slave end of a wave channel (`pds.protocol.wave_channel.WaveSlave`, the Chopra–Spong–Lozano
  coupling with per-direction wave-energy bounding), fed by its master's signed packets and
  stepped once per tick with the end effector's position relative to where it was on the
  session's first tick; the force is F_sd − λΛẋ (the CSL slave law on the end effector, Λ its
  translational inertia), clipped to the force limit, and the robot's packet back is sent after
  the tick. The watchdog, the budget and the TTL hold as for wrenches: a silent master's force
  ramps to zero.

At most `MAX_OPEN_SESSIONS` are open per robot, and a tick looks at most at
`MAX_WRENCH_MESSAGES_PER_TICK` messages, so a tick's cost is bounded whatever the clients do.
"""

from __future__ import annotations

import math
import secrets
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from pds.protocol import keys
from pds.protocol.commands import SessionGrant, SessionLimits, SessionStatus, TeleopStatus
from pds.protocol.state_wire import (
    TELEOP_MASTER_CONTEXT,
    TELEOP_SLAVE_CONTEXT,
    WRENCH_TAG_SIZE,
    WireError,
    WrenchSigner,
    decode_wrench,
)
from pds.protocol.wave_channel import (
    MAX_AXES,
    GapPolicy,
    WaveSettings,
    WaveSlave,
    wave_packet_size,
)
from pds.server.control.robot_model import RobotKinematics

FloatArray = NDArray[np.float64]

SILENCE_S = 0.1
"""No message for this long [s] and the session's wrench starts ramping to zero."""
RAMP_S = 0.03
"""Duration of that ramp [s]."""
MAX_OPEN_SESSIONS = 16
"""Sessions open at once per robot; more are refused."""
MAX_WRENCH_MESSAGES_PER_TICK = 32
"""Wrench messages a tick takes from its inbox (16 sessions at 200 Hz bring 3.2 a tick); the
rest wait for the next tick."""
EXHAUSTED_J = 1e-9
"""A budget with less than this left is spent [J]."""
PASSIVITY_EVENT_S = 1.0
"""A two-port session's `passivity_limited` event comes at most this often [s]."""
TELEOP_MESSAGE_SIZES = frozenset(
    wave_packet_size(axes) + WRENCH_TAG_SIZE for axes in range(1, MAX_AXES + 1)
)
"""Sizes of a signed master packet: anything else is rejected unread."""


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


class TeleopSlave:
    """The robot's end of a teleoperation session: the wave channel's slave, its signers, and
    the packet to send back after the tick.

    Args:
        limits: The session's limits (with `teleop` set).
        period_s: The control period [s].
        key: The session key; robot, session: the ids (for the signatures).
    """

    def __init__(
        self, limits: SessionLimits, period_s: float, key: str, robot: str, session: str
    ) -> None:
        settings = limits.teleop
        assert settings is not None
        self.wave = WaveSlave(
            WaveSettings(
                impedance=settings.impedance_N_s_m,
                lam=settings.lam_per_s,
                gain=settings.gain_N_s_m,
                period_s=period_s,
                axes=settings.axes,
                gap=GapPolicy(settings.gap),
            )
        )
        self.axes = settings.axes
        self.lam = settings.lam_per_s
        self.max_force_N = limits.max_force_N
        self.master_signer = WrenchSigner(key, robot, session, TELEOP_MASTER_CONTEXT)
        self.slave_signer = WrenchSigner(key, robot, session, TELEOP_SLAVE_CONTEXT)
        self.reply_key = keys.teleop_slave(robot, session)
        self.origin: FloatArray | None = None
        self.outgoing: bytes | None = None

    def receive(self, message: bytes) -> None:
        """Take one signed master packet; WireError (reason for counters) if it is not one."""
        body = self.master_signer.open(message)
        if body is None:
            raise WireError("teleop packet: the tag does not match the session key", "bad_tag")
        self.wave.receive(body)

    def step(
        self, now_s: float, position: FloatArray, velocity: FloatArray, momentum: FloatArray
    ) -> FloatArray:
        """The session's wrench for the coming tick [N, N m], world axes, from the end
        effector's `position` [m], `velocity` ẋ [m/s] and Λẋ [kg m/s] (Λ its translational
        inertia); the packet to send back is left in `outgoing`."""
        origin = self.origin
        if origin is None:
            origin = self.origin = position.copy()
        axes = self.axes
        relative = position - origin
        if axes < 3:
            relative, velocity = relative[:axes], velocity[:axes]
        tick = self.wave.step(now_s, relative, velocity)
        # The CSL slave law τ_s = −Λ λ ẋ + F_sd makes the arm passive in (F_sd, r). On plain
        # floats: three components cost less so than as arrays.
        lam = self.lam
        inertial = momentum.tolist()
        force = [0.0, 0.0, 0.0]
        for axis, command in enumerate(tick.command.tolist()):
            force[axis] = command - lam * inertial[axis]
        norm = math.hypot(*force)
        if norm > self.max_force_N:
            shrink = self.max_force_N / norm
            force = [shrink * f for f in force]
        self.outgoing = self.slave_signer.sign(tick.packet)
        return np.array((*force, 0.0, 0.0, 0.0))

    def status(self) -> TeleopStatus:
        wave = self.wave
        report = wave.report()
        return TeleopStatus(
            origin_m=None if self.origin is None else [float(v) for v in self.origin],
            stored_energy_J=wave.stored_energy_view_J,
            received=report.received,
            stale=report.stale,
            gaps=report.gaps,
            clipped=report.clipped,
            clipped_energy_J=report.clipped_energy_J,
        )


@dataclass
class WrenchSession:
    """One session's state, in controller time [s]."""

    session_id: str
    key: str
    label: str
    limits: SessionLimits
    signer: WrenchSigner
    opened_s: float
    last_message_s: float
    wrench: FloatArray = field(default_factory=lambda: np.zeros(6))
    messages: int = 0
    rejected: int = 0
    work_J: float = 0.0
    last_sequence: int = -1
    exhausted_s: float | None = None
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

    def scale(self, now_s: float) -> float:
        """Share of the last accepted wrench the watchdog still lets through at `now_s`."""
        if self.exhausted_s is not None:
            return 0.0
        start = self.last_message_s + SILENCE_S
        if now_s <= start:
            return 1.0
        return max(0.0, 1.0 - (now_s - start) / RAMP_S)

    def status(self, now_s: float, applied: FloatArray | None = None) -> SessionStatus:
        teleop = self.teleop
        wrench = self.scale(now_s) * self.wrench if applied is None else applied
        state = (
            "exhausted"
            if self.exhausted_s is not None
            else ("active" if self.scale(now_s) == 1.0 else "silent")
        )
        return SessionStatus(
            label=self.label,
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


def solve3(matrix: FloatArray, vector: FloatArray) -> FloatArray:
    """x with `matrix` x = `vector`, for a 3×3 symmetric positive definite matrix, by Cramer's
    rule on floats (a tenth of `np.linalg.solve`'s cost at this size)."""
    (a, b, c), (d, e, f), (g, h, i) = matrix.tolist()
    x, y, z = vector.tolist()
    co_a, co_b, co_c = e * i - f * h, f * g - d * i, d * h - e * g
    determinant = a * co_a + b * co_b + c * co_c
    return np.array(
        (
            (x * co_a + y * (c * h - b * i) + z * (b * f - c * e)) / determinant,
            (x * co_b + y * (a * i - c * g) + z * (c * d - a * f)) / determinant,
            (x * co_c + y * (b * g - a * h) + z * (a * e - b * d)) / determinant,
        )
    )


def budget_scale(own_work_J: float, other_work_J: float, remaining_J: float) -> float:
    """The share σ ∈ [0, 1] of a session's wrench W to apply so that its predicted work fits in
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


class SessionTable:
    """All open sessions of one robot."""

    def __init__(self, robot: str, period_s: float = 1e-3) -> None:
        self._robot = robot
        self._period_s = period_s
        self._sessions: dict[str, WrenchSession] = {}
        self._applied: dict[str, FloatArray] = {}
        self.rejected_total = 0
        self.worst_margin_J = 0.0
        """The lowest passivity margin any two-port session has had [J] (0 if none went
        below): what the audit checks."""
        self._closed_port_totals = (0.0, 0.0, 0)

    def __len__(self) -> int:
        return len(self._sessions)

    def open(self, limits: SessionLimits, label: str, now_s: float) -> SessionGrant:
        """A new session and its capability; SessionRefusedError when too many are open."""
        if len(self._sessions) >= MAX_OPEN_SESSIONS:
            raise SessionRefusedError(
                "session_cap",
                f"{MAX_OPEN_SESSIONS} sessions are open, the most a robot takes; close one "
                "first (or let one expire)",
            )
        session_id = secrets.token_hex(8)
        while session_id in self._sessions:  # 64 random bits: practically never
            session_id = secrets.token_hex(8)
        key = secrets.token_urlsafe(32)
        robot = self._robot
        teleop = (
            None
            if limits.teleop is None
            else TeleopSlave(limits, self._period_s, key, robot, session_id)
        )
        self._sessions[session_id] = WrenchSession(
            session_id,
            key,
            label,
            limits,
            WrenchSigner(key, robot, session_id),
            opened_s=now_s,
            last_message_s=now_s,
            teleop=teleop,
        )
        return SessionGrant(
            session=session_id,
            key=key,
            wrench_key=keys.wrench(robot, session_id),
            teleop_master_key=None if teleop is None else keys.teleop_master(robot, session_id),
            teleop_slave_key=None if teleop is None else teleop.reply_key,
            label=label,
            limits=limits,
            expires_in_s=limits.ttl_s,
        )

    def owned(self, session_id: str, key: str) -> WrenchSession:
        """The session if `key` is its key; SessionRefusedError otherwise (the same for an
        unknown id as for a wrong key, so that the answer tells nothing about other sessions)."""
        session = self._sessions.get(session_id)
        if session is None or not secrets.compare_digest(session.key.encode(), key.encode()):
            raise SessionRefusedError("bad_key", f"no open session {session_id!r} with that key")
        return session

    def close(self, session_id: str, key: str) -> None:
        """Close an owned session (SessionRefusedError if not); its wrench stops at once."""
        self._forget(self.owned(session_id, key))

    def receive(self, session_id: str, payload: bytes, now_s: float) -> WireError | None:
        """Take one wrench message; the reason if it was rejected, else None."""
        session = self._sessions.get(session_id)
        if session is None:
            self.rejected_total += 1
            return WireError("no open session with that id", "unknown_session")
        if session.teleop is not None:
            return self._reject(
                session,
                WireError(
                    "a teleoperation session takes master packets on its teleop key, not "
                    "wrench messages",
                    "not_teleop",
                ),
            )
        try:
            sequence, values, energy_in = decode_wrench(payload, session.signer)
        except WireError as err:
            return self._reject(session, err)
        if session.exhausted_s is not None:
            return self._reject(session, WireError("energy budget spent", "budget_spent"))
        if sequence <= session.last_sequence:
            return self._reject(
                session,
                WireError(
                    f"sequence {sequence} not after {session.last_sequence}", "stale_sequence"
                ),
            )
        # hypot does not overflow: 1e300 N m is a torque above the limit, not an OverflowError.
        force = math.hypot(*values[:3])
        torque = math.hypot(*values[3:])
        limits = session.limits
        if force > limits.max_force_N:
            return self._reject(
                session,
                WireError(
                    f"force {force:.3g} N above the limit {limits.max_force_N:g} N", "over_limit"
                ),
            )
        if torque > limits.max_torque_Nm:
            return self._reject(
                session,
                WireError(
                    f"torque {torque:.3g} N m above the limit {limits.max_torque_Nm:g} N m",
                    "over_limit",
                ),
            )
        if session.two_port:
            if energy_in is None:
                return self._reject(
                    session,
                    WireError(
                        f"the session was opened with passivity {session.limits.passivity!r}: "
                        "its messages must report the energy in",
                        "energy_missing",
                    ),
                )
            if energy_in < session.energy_in_J:
                return self._reject(
                    session,
                    WireError(
                        f"energy in {energy_in:.6g} J below the {session.energy_in_J:.6g} J "
                        "reported before: it may only grow",
                        "energy_decreased",
                    ),
                )
            session.energy_in_J = energy_in
        session.wrench = np.array(values)
        session.last_sequence = sequence
        session.last_message_s = now_s
        session.messages += 1
        return None

    def receive_teleop(self, session_id: str, payload: bytes, now_s: float) -> WireError | None:
        """Take one signed master packet of a teleoperation session; the reason if it was
        rejected (nothing changed then), else None."""
        session = self._sessions.get(session_id)
        if session is None:
            self.rejected_total += 1
            return WireError("no open session with that id", "unknown_session")
        teleop = session.teleop
        if teleop is None:
            return self._reject(
                session, WireError("not a teleoperation session: send wrenches", "not_teleop")
            )
        if session.exhausted_s is not None:
            return self._reject(session, WireError("energy budget spent", "budget_spent"))
        try:
            teleop.receive(payload)
        except WireError as err:  # WavePacketError included: malformed, or b, λ, axes differ
            return self._reject(session, err)
        session.last_message_s = now_s
        session.messages += 1
        return None

    def teleop_end(self, session_id: str) -> TeleopSlave | None:
        """The slave end of an open teleoperation session (for simulations and benchmarks)."""
        session = self._sessions.get(session_id)
        return None if session is None else session.teleop

    @property
    def teleoperated(self) -> bool:
        """Whether a teleoperation session is open."""
        return any(s.teleop is not None for s in self._sessions.values())

    def step_teleop(
        self, now_s: float, position: FloatArray, velocity: FloatArray, momentum: FloatArray
    ) -> None:
        """Step every teleoperation session's slave end: its wrench for the coming tick."""
        for session in self._sessions.values():
            if session.teleop is not None:
                session.wrench = session.teleop.step(now_s, position, velocity, momentum)

    def take_outgoing(self) -> list[tuple[str, bytes]]:
        """(key, packet) of every teleoperation session's packet back from the last tick."""
        outgoing = []
        for session in self._sessions.values():
            teleop = session.teleop
            if teleop is not None and teleop.outgoing is not None:
                outgoing.append((teleop.reply_key, teleop.outgoing))
                teleop.outgoing = None
        return outgoing

    def public_name(self, session_id: str) -> str | None:
        """How events may name an open session (its label), None if it is not open."""
        session = self._sessions.get(session_id)
        return None if session is None else f"session {session.public_name}"

    def count_unread(self, session_id: str) -> None:
        """Count a message rejected before it was read (its size was wrong)."""
        self.rejected_total += 1
        session = self._sessions.get(session_id)
        if session is not None:
            session.rejected += 1

    def _reject(self, session: WrenchSession, err: WireError) -> WireError:
        session.rejected += 1
        self.rejected_total += 1
        return err

    def expire(self, now_s: float) -> list[str]:
        """Close the sessions whose TTL has passed; their labels."""
        expired = [s for s in self._sessions.values() if now_s >= s.opened_s + s.limits.ttl_s]
        for session in expired:
            self._forget(session)
        return [s.public_name for s in expired]

    def _forget(self, session: WrenchSession) -> None:
        """Close `session`, keeping its two-port totals in `port_totals`."""
        del self._sessions[session.session_id]
        self._applied.pop(session.session_id, None)
        if session.two_port:
            energy_in, delivered, interventions = self._closed_port_totals
            self._closed_port_totals = (
                energy_in + session.energy_in_J,
                delivered + session.delivered_J,
                interventions + session.interventions,
            )

    def port_totals(self) -> tuple[float, float, int]:
        """(E_in [J], E_out [J], interventions) summed over every two-port session so far,
        closed ones included."""
        energy_in, delivered, interventions = self._closed_port_totals
        for session in self._sessions.values():
            if session.two_port:
                energy_in += session.energy_in_J
                delivered += session.delivered_J
                interventions += session.interventions
        return energy_in, delivered, interventions

    def applied_total(self) -> FloatArray:
        """The sum of the wrenches applied over the last tick (world axes) [N, N m]."""
        total = np.zeros(6)
        for wrench in self._applied.values():
            total += wrench
        return total

    def wrenches(
        self, now_s: float, motion: PortMotion | None
    ) -> list[tuple[WrenchSession, FloatArray]]:
        """Each session's wrench to apply over the coming tick: after the watchdog, and scaled
        so that its predicted work fits in what is left of its budget (`motion` predicts the
        displacement; None: the first tick, the arm starts at rest and nothing is scaled)."""
        candidates = [(s, s.scale(now_s) * s.wrench) for s in self._sessions.values()]
        applied = candidates
        if motion is not None and any(w.any() for _s, w in candidates):
            total = np.zeros(6)
            for _session, wrench in candidates:
                total += wrench
            everything = motion.free_displacement + motion.response @ total
            applied = []
            for session, wrench in candidates:
                own = motion.response @ wrench
                own_work = float(wrench @ own)
                other_work = float(wrench @ (everything - own))
                share = budget_scale(own_work, other_work, session.remaining_J)
                session.last_share = share
                if session.limits.passivity == "enforce":
                    passive_share = budget_scale(own_work, other_work, session.margin_J)
                    if passive_share < share:
                        share = passive_share
                        session.interventions += 1
                applied.append((session, share * wrench if share < 1.0 else wrench))
        self._applied = {s.session_id: w for s, w in applied}
        return applied

    def account(
        self,
        applied: list[tuple[WrenchSession, FloatArray]],
        twist_displacement: FloatArray,
        now_s: float,
    ) -> list[str]:
        """Add each session's work over the last tick (wrench · J Δq); labels now exhausted."""
        exhausted = []
        for session, wrench in applied:
            work = float(wrench @ twist_displacement)
            if work > 0.0:
                session.work_J += work
            session.delivered_J += work
            if session.two_port and session.margin_J < self.worst_margin_J:
                self.worst_margin_J = session.margin_J
            spent = session.last_share < 1.0 or session.remaining_J < EXHAUSTED_J
            if session.exhausted_s is None and spent:
                session.exhausted_s = now_s
                exhausted.append(session.public_name)
        return exhausted

    def statuses(self, now_s: float) -> list[SessionStatus]:
        return [s.status(now_s, self._applied.get(s.session_id)) for s in self._sessions.values()]

    def passivity_events(self, now_s: float, tolerance_J: float) -> list[tuple[str, str]]:
        """Events (kind, detail) of the two-port sessions since the last call: the passivity
        controller acting (at most once per `PASSIVITY_EVENT_S` per session), and a session
        that only observes going active (once)."""
        events = []
        for session in self._sessions.values():
            if not session.two_port:
                continue
            name = session.public_name
            margin = session.margin_J
            if (
                session.interventions > session.reported_interventions
                and now_s - session.reported_at_s >= PASSIVITY_EVENT_S
            ):
                session.reported_interventions = session.interventions
                session.reported_at_s = now_s
                events.append(
                    (
                        "passivity_limited",
                        f"session {name}: the passivity controller reduced its wrench on "
                        f"{session.interventions} ticks so far ({session.delivered_J:.3f} J "
                        f"delivered of {session.energy_in_J:.3f} J put in)",
                    )
                )
            if not session.reported_active and margin < -tolerance_J:
                session.reported_active = True
                events.append(
                    (
                        "port_active",
                        f"session {name}: delivered {-margin:.3g} J more than its client put "
                        "in: the network made energy (the audit fails)",
                    )
                )
        return events


class SessionForcePort:
    """The open sessions as the control loop's virtual force port (`VirtualForcePort`): each
    tick, the last tick's work is booked to each session's budget, sessions past their TTL
    close, and the sum of the sessions' wrenches (each scaled to its budget) is returned, for
    the loop to add to the command as Jᵀ F.

    Args:
        sessions: The robot's sessions.
        period_s: Control period [s].
        event: Publishes an event (kind, detail): a session exhausted or expired.
    """

    def __init__(
        self, sessions: SessionTable, period_s: float, event: Callable[[str, str], None]
    ) -> None:
        self._sessions = sessions
        self._period_s = period_s
        self._event = event
        self._applied: list[tuple[WrenchSession, FloatArray]] = []
        self._previous: tuple[FloatArray, FloatArray, FloatArray] | None = None
        self.applied_scale = 1.0
        """The share of the last tick's wrench the loop let through (its torque headroom)."""

    def __call__(
        self, kin: RobotKinematics, q: FloatArray, dq: FloatArray, now_s: float
    ) -> FloatArray | None:
        sessions = self._sessions
        previous = self._previous
        self._previous = (q, dq, kin.jacobian)
        if previous is not None and self._applied:
            previous_q, _previous_dq, previous_jacobian = previous
            scale = self.applied_scale
            applied = self._applied if scale == 1.0 else [(s, scale * w) for s, w in self._applied]
            for name in sessions.account(applied, previous_jacobian @ (q - previous_q), now_s):
                self._event("session_exhausted", f"session {name}: energy budget spent")
        for name in sessions.expire(now_s):
            self._event("session_expired", f"session {name}: its TTL ended")
        if not len(sessions):
            self._applied = []
            return None
        motion = None if previous is None else self._motion(kin, dq, previous[1])
        if sessions.teleoperated:
            if motion is None:
                jacobian = kin.jacobian[:3]
                mobility = jacobian @ kin.mass_matrix_inverse @ jacobian.T
            else:
                mobility = motion.response[:3, :3] / (0.5 * self._period_s**2)
            momentum = solve3(mobility, kin.linear_velocity)
            sessions.step_teleop(now_s, kin.position, kin.linear_velocity, momentum)
        self._applied = sessions.wrenches(now_s, motion)
        wrench = np.zeros(6)
        for _session, session_wrench in self._applied:
            wrench += session_wrench
        return wrench

    def _motion(self, kin: RobotKinematics, dq: FloatArray, previous_dq: FloatArray) -> PortMotion:
        """The end effector's predicted motion over the coming tick, for the session budgets."""
        period = self._period_s
        jacobian = kin.jacobian
        response = (0.5 * period**2) * (jacobian @ kin.mass_matrix_inverse @ jacobian.T)
        # The measured acceleration includes the last tick's wrench; its part is taken out so
        # that the prediction adds this tick's wrench instead.
        free = jacobian @ (dq * period + 0.5 * period * (dq - previous_dq))
        free -= response @ (self.applied_scale * self._sessions.applied_total())
        return PortMotion(free, response)
