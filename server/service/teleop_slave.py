"""The robot's end of a teleoperation session: the wave channel's slave on the end effector.

Each tick, in two halves around the control law:

1. `step` (before the law): the master's wave, bounded by the energy the master reported
   sent, gives the channel force F_sd (`WaveSlave.couple`), and the CSL slave law
   F = F_sd − λΛẋ on the end effector (Λ its translational inertia), clipped to the session's
   force limit, is the session's wrench;
2. `finish` (after the tick): the session's wrench may have been cut further, by its budget,
   by the robot's bounds and by the loop's torque headroom. The channel's end exerted
   F_sd' = F_applied + λΛẋ, and the wave back is formed from that (`WaveSlave.send`), so that
   the slave port's power is F_sd'·r_sd = ½(u_s² − v_s²) exactly: the channel's energy ledger
   holds for the force the robot felt, not for the one the wave asked for.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from pds.protocol import keys
from pds.protocol.commands import SessionLimits, TeleopStatus
from pds.protocol.state_wire import (
    TELEOP_MASTER_CONTEXT,
    TELEOP_SLAVE_CONTEXT,
    WireError,
    WrenchSigner,
)
from pds.protocol.wave_channel import GapPolicy, WaveCoupling, WaveSettings, WaveSlave, WaveTick

FloatArray = NDArray[np.float64]


class SlaveExchange(NamedTuple):
    """One tick at the slave's port, for simulations that check its ledger.

    Attributes:
        tick: The wave in and out, and the packet.
        exerted: F_sd', the channel force the robot felt, shape (n,) [N].
        asked: F_sd, the channel force the wave asked for, before any limit, shape (n,) [N].
    """

    tick: WaveTick
    exerted: FloatArray
    asked: FloatArray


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
        if settings is None:
            raise ValueError("a teleoperation slave needs limits with teleop settings")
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
        self._pending: tuple[float, WaveCoupling, list[float]] | None = None
        """This tick's (time, coupling, λΛẋ per channel axis), until `finish`."""
        self.last_exchange: SlaveExchange | None = None
        """The last tick at the port (simulations)."""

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
        effector's `position` [m], `velocity` ẋ [m/s] and Λẋ [kg m/s]; `finish` must follow
        with the share of it that was applied."""
        origin = self.origin
        if origin is None:
            origin = self.origin = position.copy()
        axes = self.axes
        relative = position - origin
        if axes < 3:
            relative, velocity = relative[:axes], velocity[:axes]
        coupling = self.wave.couple(relative, velocity)
        # The CSL slave law τ_s = −Λ λ ẋ + F_sd makes the arm passive in (F_sd, r). On plain
        # floats: three components cost less so than as arrays.
        lam = self.lam
        inertial = momentum.tolist()
        damping = [lam * inertial[axis] for axis in range(axes)]
        force = [0.0, 0.0, 0.0]
        for axis, command in enumerate(coupling.force.tolist()):
            force[axis] = command - damping[axis]
        norm = math.hypot(*force)
        if norm > self.max_force_N:
            shrink = self.max_force_N / norm
            force = [shrink * f for f in force]
        self._pending = (now_s, coupling, damping)
        return np.array((*force, 0.0, 0.0, 0.0))

    def finish(self, applied: FloatArray | None) -> None:
        """Form the wave back from the wrench actually `applied` over the tick [N, N m] (None:
        none was) and leave its signed packet in `outgoing`. Nothing without a `step` since
        the last call."""
        pending = self._pending
        if pending is None:
            return
        self._pending = None
        now_s, coupling, damping = pending
        exerted = [0.0] * self.axes
        applied_force = (0.0, 0.0, 0.0) if applied is None else applied[:3].tolist()
        for axis in range(self.axes):
            exerted[axis] = applied_force[axis] + damping[axis]
        force = np.array(exerted)
        tick = self.wave.send(now_s, coupling, force)
        self.last_exchange = SlaveExchange(tick, force, coupling.force)
        self.outgoing = self.slave_signer.sign(tick.packet)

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
