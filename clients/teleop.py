"""`pds teleop`: a simulated haptic master that teleoperates a robot's end effector over Zenoh.

The master (`SimulatedMaster`: a damped point mass, an operator's PD hand tracking a target,
the Chopra–Spong–Lozano master law and the wave channel's master end) runs here at its own
period; the slave end runs in the controller's 1 kHz tick (a teleoperation session,
`SessionLimits.teleop`). Every period this process takes the robot's packets that arrived,
steps the master, and puts its packet, signed with the session key, on the session's master
key. Both ends bound the wave energy they use by what the other reported sent, so the channel
stays passive whatever the network between them does (`pds relay` makes it worse on purpose).

Positions are the master's q and the end effector's x − x₀ (x₀: where it was on the session's
first tick): with λ > 0 the channel drives them together despite the delay and any initial
offset, and at steady contact the force reflected to the master (F_md) tracks the force the
robot meets.

Needs only the base install (no MuJoCo, no pinocchio).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from pds.clients.fleet import Fleet
from pds.clients.haptic_master import HapticDevice, OperatorHand, SimulatedMaster, Trajectory
from pds.clients.robot_link import RobotLink
from pds.protocol.commands import SessionLimits, TeleopSettings
from pds.protocol.state_wire import TELEOP_MASTER_CONTEXT, TELEOP_SLAVE_CONTEXT, WrenchSigner
from pds.protocol.wave_channel import GapPolicy, WavePacketError, WaveSettings

FloatArray = NDArray[np.float64]

MASTER_PERIOD_S = 0.002
"""The master's period [s]: 500 Hz, what a Python loop keeps on a shared machine."""
INBOX = 1024
"""Robot packets kept between two master periods; more are dropped (and counted)."""


@dataclass(frozen=True)
class MasterDesign:
    """The simulated device and its operator.

    Attributes:
        mass_kg: The device's mass M_m [kg].
        damping_N_s_m: Its own damping [N s/m].
        hand_stiffness_N_m: The operator's K_h [N/m].
        hand_damping_N_s_m: The operator's D_h [N s/m].
        gain_N_s_m: The master's coordinating gain K_m [N s/m].
        start_m: The device's initial q [m] (an offset from the robot's start is allowed).
    """

    mass_kg: float = 1.0
    damping_N_s_m: float = 2.0
    hand_stiffness_N_m: float = 200.0
    hand_damping_N_s_m: float = 20.0
    gain_N_s_m: float = 100.0
    start_m: tuple[float, ...] = (0.0, 0.0, 0.0)


@dataclass
class TeleopSample:
    """One master period, for plots and checks. Positions [m], forces [N], energy [J]."""

    time_s: float
    master_m: list[float]
    slave_m: list[float] | None
    reflected_N: list[float]
    hand_N: list[float]
    stored_energy_J: float


@dataclass
class TeleopReport:
    """What a teleoperation run did (see `run_teleop`)."""

    seconds: float
    periods: int
    late_periods: int
    received: int
    rejected: int
    dropped: int
    min_stored_energy_J: float
    final_master_m: list[float]
    final_slave_m: list[float] | None
    final_error_m: float | None
    reflected_N: list[float]
    slave_channel: dict[str, Any] | None = None
    """The slave end's channel at the end (`TeleopStatus`), None if the controller did not
    answer."""
    samples: list[TeleopSample] = field(default_factory=list, repr=False)

    def summary(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "samples"}


def run_teleop(
    link: RobotLink,
    target: Trajectory,
    seconds: float,
    settings: TeleopSettings | None = None,
    design: MasterDesign | None = None,
    limits: SessionLimits | None = None,
    period_s: float = MASTER_PERIOD_S,
    keep_samples: bool = False,
    on_period: Callable[[TeleopSample], None] | None = None,
) -> TeleopReport:
    """Teleoperate `link`'s robot for `seconds` of wall time with a simulated master whose
    operator tracks `target` (positions relative to the start of both ends).

    Args:
        link: A connected robot.
        target: The operator's target q(t) [m] (axes as `settings.axes`).
        seconds: How long [s].
        settings: The channel (b, λ, K_s, axes, gap policy): sent to the controller.
        design: The master device and operator.
        limits: The session's other limits (force, budget, TTL); `teleop` is set from
            `settings`.
        period_s: The master's period [s].
        keep_samples: Keep every period's sample in the report.
        on_period: Called with each period's sample.
    """
    settings = settings or TeleopSettings()
    design = design or MasterDesign()
    axes = settings.axes
    limits = (limits or SessionLimits(max_force_N=60.0, energy_budget_J=200.0)).model_copy(
        update={"teleop": settings}
    )
    start = np.zeros(axes)
    start[: len(design.start_m[:axes])] = design.start_m[:axes]
    master = SimulatedMaster(
        HapticDevice(design.mass_kg, design.damping_N_s_m, period_s, start),
        OperatorHand(design.hand_stiffness_N_m, design.hand_damping_N_s_m, target),
        WaveSettings(
            impedance=settings.impedance_N_s_m,
            lam=settings.lam_per_s,
            gain=design.gain_N_s_m,
            period_s=period_s,
            axes=axes,
            gap=GapPolicy(settings.gap),
        ),
    )
    inbox: deque[bytes] = deque()
    dropped = [0]
    lock = threading.Lock()

    def on_packet(sample: zenoh.Sample) -> None:
        with lock:
            if len(inbox) >= INBOX:
                dropped[0] += 1
                return
        inbox.append(sample.payload.to_bytes())

    with (
        Fleet(link.session, full_rate=True) as fleet,
        link.open_perturbation(limits, label="teleop") as session,
    ):
        grant = session.grant
        assert grant.teleop_master_key is not None and grant.teleop_slave_key is not None
        master_signer = WrenchSigner(grant.key, link.robot, grant.session, TELEOP_MASTER_CONTEXT)
        slave_signer = WrenchSigner(grant.key, link.robot, grant.session, TELEOP_SLAVE_CONTEXT)
        publisher = link.session.declare_publisher(
            grant.teleop_master_key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        subscriber = link.session.declare_subscriber(grant.teleop_slave_key, on_packet)
        try:
            report = _run(
                master,
                inbox,
                master_signer,
                slave_signer,
                publisher,
                fleet,
                session,
                link.robot,
                seconds,
                period_s,
                keep_samples,
                on_period,
            )
            final = session.status().teleop
            report.slave_channel = None if final is None else final.model_dump()
        finally:
            subscriber.undeclare()
            publisher.undeclare()
    report.dropped = dropped[0]
    return report


def _run(
    master: SimulatedMaster,
    inbox: deque[bytes],
    master_signer: WrenchSigner,
    slave_signer: WrenchSigner,
    publisher: Any,
    fleet: Fleet,
    session: Any,
    robot: str,
    seconds: float,
    period_s: float,
    keep_samples: bool,
    on_period: Callable[[TeleopSample], None] | None,
) -> TeleopReport:
    axes = master.device.axes
    origin: FloatArray | None = None
    received = rejected = late = 0
    min_energy = math.inf
    samples: list[TeleopSample] = []
    slave: list[float] | None = None
    reflected = np.zeros(axes)
    periods = round(seconds / period_s)
    start = time.monotonic()
    next_origin_check = start
    for k in range(periods):
        now = k * period_s
        while inbox:
            body = slave_signer.open(inbox.popleft())
            if body is None:
                rejected += 1
                continue
            try:
                master.receive(body)
                received += 1
            except WavePacketError:
                rejected += 1
        tick = master.step(now)
        publisher.put(master_signer.sign(tick.wave.packet))
        reflected = tick.wave.channel_force
        energy = master.wave.stored_energy_view_J
        min_energy = min(min_energy, energy)
        if origin is None and time.monotonic() >= next_origin_check:
            # x₀ is set on the slave's first tick: ask for it until it is there (rarely).
            next_origin_check = time.monotonic() + 0.1
            teleop = session.status().teleop
            if teleop is not None and teleop.origin_m is not None:
                origin = np.asarray(teleop.origin_m)
        latest = fleet.latest(robot)
        if origin is not None and latest is not None:
            slave = (latest.frame.ee_position - origin)[:axes].tolist()
        sample = TeleopSample(
            time_s=now,
            master_m=master.device.position.tolist(),
            slave_m=slave,
            reflected_N=reflected.tolist(),
            hand_N=tick.hand_force.tolist(),
            stored_energy_J=energy,
        )
        if keep_samples:
            samples.append(sample)
        if on_period is not None:
            on_period(sample)
        deadline = start + (k + 1) * period_s
        pause = deadline - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        else:
            late += 1
    final_master = master.device.position.tolist()
    error = None if slave is None else float(math.dist(final_master, slave))
    return TeleopReport(
        seconds=seconds,
        periods=periods,
        late_periods=late,
        received=received,
        rejected=rejected,
        dropped=0,
        min_stored_energy_J=min_energy if math.isfinite(min_energy) else 0.0,
        final_master_m=final_master,
        final_slave_m=slave,
        final_error_m=error,
        reflected_N=reflected.tolist(),
        samples=samples,
    )
