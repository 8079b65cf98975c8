"""`pds fake-robot`: the reference driver of the bridge protocol (docs/bridge.md). MuJoCo's arm
in a process of its own, driven over UDP as a real arm's driver would drive it, with the same
rules: its watchdog, its torque and torque-rate limits, its own hold.

Each period (1 ms for the packaged models), on CLOCK_MONOTONIC:

1. read the simulated arm's state; send it to the controller (with the last command applied,
   and the driver's flags: holding, a fault);
2. wait for the command that answers it, until `ANSWER_WINDOW` of the period has passed; a
   command that comes later is used from the next period on (counted as late); the time from
   sending the state to taking its answer is the bridge's round trip (`round_trip_us`);
3. `DriverSafety` makes the torque: the command's, or the hold's (gravity compensation and
   joint damping by the simulator's own model) when no command came within the watchdog or
   the controller said hold, within the torque limits and the rate limit;
4. write it and step the simulation; wait for the next period.

For tests it makes things worse on purpose: delay, jitter and loss on the link (each way), a
stall (nothing gets through either way for a while), and a power cut (the brakes hold the
arm where it is, and the driver reports fault `power_cut` from then on). At exit (SIGTERM,
SIGINT, or `--seconds`) it writes a report: what the rules did, every watchdog trip with its
CLOCK_MONOTONIC time, the link's counts, and how late commands came.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pds.protocol.bridge_wire import Command, DriverHello, DriverState
from pds.sim_backend.backend import FloatArray
from pds.sim_backend.bridge.driver_link import DriverLink, LinkFaults
from pds.sim_backend.bridge.driver_safety import DriverSafety
from pds.sim_backend.mujoco_backend import MujocoBackend
from pds.sim_backend.pacing import TickPacer, use_realtime_scheduling

ANSWER_WINDOW = 0.7
"""Share of the period the driver waits for the command that answers its state (the rest is
the step's: a real arm's driver has the whole period minus its own work)."""
HOLD_DAMPING_NMS_PER_RAD = 5.0
"""The driver's hold: joint damping [N·m·s/rad], beside gravity compensation."""
POWER_CUT = 1
"""`FAULT_CODES` code of a power cut."""
ROUND_TRIPS_KEPT = 600_000
"""State-to-command round trips kept for the report (the last 10 minutes at 1 kHz)."""


@dataclass(frozen=True)
class FakeRobotOptions:
    """How the fake robot runs.

    Attributes:
        controller: The controller's bridge address (host, port).
        bridge_key: The bridge's pre-shared key (None: no authentication, a trusted bench).
        start_q: Joint positions to start from [rad].
        bind_host: The interface to send from.
        watchdog_ms: Hold after this long without a command [ms].
        torque_rate_limit_Nm_per_s: The driver's rate limit, every joint [N·m/s].
        faults: What the link does on purpose (None: nothing).
        power_cut_at_s: When the power goes, from the start [s] (None: never).
        realtime_priority: SCHED_FIFO priority of its loop (None: the ordinary scheduler).
        seconds: Stop after this long [s] (None: until signalled).
        report_path: Where to write the report at exit (None: nowhere).
    """

    controller: tuple[str, int]
    bridge_key: bytes | None
    start_q: FloatArray
    bind_host: str = "127.0.0.1"
    watchdog_ms: int = 5
    torque_rate_limit_Nm_per_s: float = 1000.0
    faults: LinkFaults | None = None
    power_cut_at_s: float | None = None
    realtime_priority: int | None = None
    seconds: float | None = None
    report_path: Path | None = None


class _GravityModel:
    """g(q) by the simulator's own model, on a scratch MjData (the simulation is untouched)."""

    def __init__(self, backend: MujocoBackend) -> None:
        self._model = backend.model
        self._scratch = mujoco.MjData(self._model)
        self._gravity = np.zeros(backend.dof)

    def hold(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        scratch = self._scratch
        scratch.qpos[:] = q
        scratch.qvel[:] = 0.0
        mujoco.mj_kinematics(self._model, scratch)
        mujoco.mj_comPos(self._model, scratch)
        mujoco.mj_rne(self._model, scratch, 0, self._gravity)
        return self._gravity - HOLD_DAMPING_NMS_PER_RAD * dq


def _answers(sequence: int) -> Callable[[Command], bool]:
    """Whether a command answers the state of `sequence` (or a later one)."""
    return lambda command: command.state_sequence >= sequence


def run_fake_robot(
    backend: MujocoBackend, model_name: str, options: FakeRobotOptions, stop: threading.Event
) -> dict[str, Any]:
    """Drive `backend` behind the bridge until `stop` (or `options.seconds`); the report."""
    period_s = backend.period_s
    backend.reset(options.start_q)
    torque_limits = -backend.model.jnt_actfrcrange[:, 0].copy()
    if not (torque_limits > 0).all():
        torque_limits = np.full(backend.dof, np.inf)
    rate_limits = np.full(backend.dof, options.torque_rate_limit_Nm_per_s)
    hello = DriverHello(
        backend.dof,
        options.watchdog_ms,
        round(period_s * 1e6),
        torque_limits,
        rate_limits,
        model_name,
    )
    gravity = _GravityModel(backend)
    safety = DriverSafety(
        backend.dof, period_s, options.watchdog_ms / 1e3, torque_limits, rate_limits, gravity.hold
    )
    link = DriverLink(
        options.controller,
        hello,
        key=options.bridge_key,
        bind_host=options.bind_host,
        faults=options.faults,
        on_new_controller=safety.follow_new_controller,
    )
    # No spin before each deadline: the driver would hold a core the controller beside it on
    # the same machine needs (a real driver has its own); its periods start ~0.1 ms late.
    pacer = TickPacer(period_s, spin_s=0.0)
    periods = None if options.seconds is None else round(options.seconds / period_s)
    applied: Command | None = None
    late_commands = 0
    braked_q: FloatArray | None = None
    power_cut_ns: int | None = None
    torque = np.zeros(backend.dof)
    sequence = 0
    round_trips_ns = np.zeros(ROUND_TRIPS_KEPT, dtype=np.int64)
    answers = 0
    print(
        f"pds fake-robot: {model_name} ({backend.dof} joints) at {link.address[0]}:"
        f"{link.address[1]}, states to {options.controller[0]}:{options.controller[1]} "
        + ("(authenticated)" if link.authenticated else "(NOT authenticated: --no-bridge-auth)"),
        flush=True,
    )
    pacer.start()
    started_s = pacer.origin_s
    try:
        while not stop.is_set() and (periods is None or sequence < periods):
            pacer.tick_started()
            now_s = time.monotonic()
            now_ns = time.monotonic_ns()
            if (
                options.power_cut_at_s is not None
                and braked_q is None
                and now_s - started_s >= options.power_cut_at_s
            ):
                safety.set_fault(POWER_CUT)
                braked_q = backend.read_state().q
                power_cut_ns = now_ns
            state = backend.read_state()
            sequence += 1
            silent = safety.holding and not safety.fault
            link.say_hello(now_s, unanswered=silent)
            link.send_state(
                DriverState(
                    sequence,
                    now_ns,
                    0 if applied is None else applied.sequence,
                    0 if applied is None else applied.controller_time_ns,
                    safety.holding,
                    safety.fault,
                    state.q,
                    state.dq,
                    torque,
                    state.external_wrench,  # the simulator's contact forces: a wrist sensor
                ),
                now_s,
            )
            answer_by = now_s + ANSWER_WINDOW * period_s
            commands = link.receive(answer_by, _answers(sequence))
            taken_ns = time.monotonic_ns()
            answered = False
            for command in commands:
                if safety.offer(command, taken_ns):
                    answered |= command.state_sequence >= sequence
            if answered:
                round_trips_ns[answers % ROUND_TRIPS_KEPT] = taken_ns - now_ns
                answers += 1
            torque = safety.torque(taken_ns, state.q, state.dq)
            if not safety.holding:
                applied = safety.last_command
                # Following the controller, but on an older command: this state's came late.
                late_commands += not answered
            backend.write_torques(torque)
            backend.step()
            if braked_q is not None:
                # The brakes: the arm stays where the power went.
                backend.data.qpos[:] = braked_q
                backend.data.qvel[:] = 0.0
                mujoco.mj_kinematics(backend.model, backend.data)
            pacer.wait_for_next_tick()
    finally:
        link.close()
    counters = safety.counters
    return {
        "model": model_name,
        "periods": sequence,
        "period_s": period_s,
        "watchdog_ms": options.watchdog_ms,
        "torque_rate_limit_Nm_per_s": options.torque_rate_limit_Nm_per_s,
        "commands_taken": counters.taken,
        "commands_dropped": dict(counters.dropped),
        "late_commands": late_commands,
        "round_trip_us": _percentiles(round_trips_ns[: min(answers, ROUND_TRIPS_KEPT)]),
        "holding_periods": counters.holding_periods,
        "clipped_torque": counters.clipped_torque,
        "clipped_rate": counters.clipped_rate,
        "max_rate_Nm_per_s": round(counters.max_rate_Nm_per_s, 3),
        "watchdog_trips": [
            {
                "time_monotonic_ns": trip.time_ns,
                "silence_ms": round(trip.silence_ns / 1e6, 3),
                "silence_before_ms": round(trip.silence_before_ns / 1e6, 3),
                "last_command": trip.last_command,
            }
            for trip in counters.trips
        ],
        "power_cut_monotonic_ns": power_cut_ns,
        "final_q": backend.read_state().q.tolist(),
        "link": link.report(),
        "pacing": pacer.report() | {"resync_schedule": None},
    }


def _percentiles(samples_ns: np.ndarray) -> dict[str, float] | None:
    """p50, p99, p99.9 and max [µs] of `samples_ns`; None without samples."""
    if not samples_ns.size:
        return None
    p50, p99, p999 = np.percentile(samples_ns / 1e3, (50, 99, 99.9))
    return {
        "p50": round(float(p50), 1),
        "p99": round(float(p99), 1),
        "p999": round(float(p999), 1),
        "max": round(float(samples_ns.max()) / 1e3, 1),
    }


def main(backend: MujocoBackend, model_name: str, options: FakeRobotOptions) -> int:
    """Run until SIGINT/SIGTERM or `options.seconds`; write the report; exit code 0."""
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    if options.realtime_priority is not None:
        try:
            use_realtime_scheduling(options.realtime_priority)
        except OSError as err:
            print(
                f"pds: error: --realtime-priority: {err.strerror} (needs root or CAP_SYS_NICE)",
                file=sys.stderr,
            )
            return 2
    report = run_fake_robot(backend, model_name, options, stop)
    text = json.dumps(report, indent=2) + "\n"
    if options.report_path is not None:
        options.report_path.write_text(text)
    trips = len(report["watchdog_trips"])
    print(
        f"pds fake-robot: stopped after {report['periods']} periods ({report['commands_taken']} "
        f"commands, {report['late_commands']} late, {trips} watchdog trips, max torque rate "
        f"{report['max_rate_Nm_per_s']:g} N·m/s)",
        file=sys.stderr,
    )
    return 0
