"""`pds franka-driver`: a Franka arm (the Panda, Franka Emika's FER) behind the bridge protocol
(docs/bridge.md), through `pylibfranka`, Franka's own Python bindings of libfranka
(docs/drivers.md).

**Untested on hardware.** It was written against pylibfranka 0.21.3's type stubs and libfranka's
sources, and is tested against a test double that follows those stubs
(tests/sim_backend/test_franka_driver.py); it has never driven a robot.

At start: connect (`Robot`); refuse a robot in a reflex (or, only when told to, recover it with
`automatic_error_recovery`) or in a user stop; set the collision behaviour (`COLLISION_*`);
load the robot's model (for its gravity vector); start torque control (`start_torque_control`,
an ActiveControl).

Each period, paced by the robot: `readOnce` returns its next state, every millisecond on the
robot's own clock, so the driver has no pacer of its own.

1. send the state to the controller: q, q̇, the measured joint torque τ_J, the last command
   applied, the driver's flags (holding, a fault);
2. take the commands that come until `ANSWER_WINDOW` of the period has passed; one that comes
   later is used from the next period on (counted as late);
3. `DriverSafety` makes the torque, in the robot's own terms. The controller's command is the
   whole joint torque, gravity included (by the controller's model), but libfranka takes the
   torque *without* gravity: the robot adds its own (`Torques`: "joint-level torque commands
   without gravity and friction"). So each command is converted as it is taken, by subtracting
   the robot's gravity vector (`Model.gravity`) at the state the command was computed from,
   and the driver's hold is joint damping alone: gravity is the robot's. The torque and
   torque-rate limits (`TORQUE_LIMITS_NM`, `TORQUE_RATE_LIMIT_NM_PER_S`) are Franka's, and bound
   that gravity-free torque, which is what Franka's limits are about;
4. `writeOnce(Torques(...))`.

An exception from libfranka (a ControlException: a reflex, a limit, the link's constraints; a
NetworkException) ends the torque loop: the robot has stopped the motion itself. The driver
lets go of the ActiveControl, reads the robot's error flags and mode (`Robot.read_once`), names
the fault by them (`fault_code`), writes no more torque, and goes on sending the robot's state
with the fault and the holding flag until it is stopped. It never recovers by itself: a reflex
means the arm hit something or crossed a limit, and a person looks before the torque loop
starts again (`pds franka-driver --recover`, a new run). A failure of the driver's own code is
reported the same way, as `driver_error`.

At a stop (SIGINT, SIGTERM, `seconds`) the driver takes no more commands, lets its watchdog
bring the torque into the hold at the rate limit, and ends the motion with that torque
(`motion_finished`), so the robot's own controller takes over from a torque near zero.

What it takes from Franka (the limits, the collision behaviour, the fault names of libfranka's
error flags) is in `franka_robot`.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pds.protocol.bridge_wire import FAULT_CODES, Command, DriverHello, DriverState
from pds.sim_backend.backend import FloatArray
from pds.sim_backend.bridge.driver_link import DriverLink
from pds.sim_backend.bridge.driver_safety import DriverSafety
from pds.sim_backend.bridge.franka_robot import (
    COLLISION_LOWER_FORCE,
    COLLISION_LOWER_TORQUE_NM,
    COLLISION_UPPER_FORCE,
    COLLISION_UPPER_TORQUE_NM,
    COMMUNICATION,
    DOF,
    DRIVER_ERROR,
    PERIOD_S,
    TORQUE_LIMITS_NM,
    TORQUE_RATE_LIMIT_NM_PER_S,
    active_errors,
    fault_code,
    franka_exceptions,
    is_exception,
)

MODEL_NAME = "panda"
"""What the driver's hello says it drives (the controller checks it against its `--robot-model`)."""

HOLD_DAMPING_NMS_PER_RAD = np.array([5.0, 5.0, 5.0, 5.0, 2.0, 2.0, 2.0])
"""The driver's hold: joint damping alone [N·m·s/rad] (the robot compensates gravity). The fake
robot's 5 on the four big joints; 2 on the wrist, whose inertia is an order smaller. A choice,
untested on hardware."""
ANSWER_WINDOW = 0.5
"""Share of the period the driver waits for the command that answers its state. The rest is
for the driver's own work and the way to the robot: Franka drops a command that misses its
cycle, and stops with `communication_constraints_violation` when too many do."""
WIND_DOWN_MARGIN_S = 0.02
"""At a stop, the driver's watchdog fires, then the torque moves into the hold at the rate
limit (at most 2 × 87 N·m, 174 ms); the motion ends once it is there, or at the latest this long
after both could have happened [s] (`wind_down_s`)."""
GRAVITY_MEMORY = 64
"""States whose gravity vector is kept, to convert a command by the state it answers [periods];
an older command is converted by the newest state's (counted)."""


class FrankaUnavailableError(RuntimeError):
    """pylibfranka is not installed."""


class FrankaStartError(RuntimeError):
    """The driver could not connect to the robot or start its torque control."""


def load_pylibfranka() -> Any:
    """The pylibfranka module; FrankaUnavailableError naming the optional extra if it is missing.
    Imported here, not at the top, so this module (and its tests) import without it."""
    try:
        import pylibfranka
    except ImportError as err:
        raise FrankaUnavailableError(
            "pds franka-driver needs pylibfranka (Franka's Python bindings, with libfranka): "
            "install the optional extra, pip install 'pds[franka]'"
        ) from err
    return pylibfranka


@dataclass(frozen=True)
class FrankaDriverOptions:
    """How the Franka driver runs.

    Attributes:
        controller: The controller's bridge address (host, port).
        bridge_key: The bridge's pre-shared key (None: no authentication, a trusted bench).
        bind_host: The interface to send from (any: the controller often runs on another
            machine than the robot's real-time one).
        watchdog_ms: Hold after this long without a command [ms].
        recover: If the robot is in a reflex at start, recover it first
            (`automatic_error_recovery`); never during a run.
        realtime: Ask libfranka to enforce real-time scheduling (Franka requires a real-time
            kernel; False lets it run without one, for a try on a desk).
        seconds: Stop after this long [s] (None: until signalled).
        report_path: Where to write the report at exit (None: nowhere).
    """

    controller: tuple[str, int]
    bridge_key: bytes | None
    bind_host: str = "0.0.0.0"
    watchdog_ms: int = 5
    recover: bool = False
    realtime: bool = True
    seconds: float | None = None
    report_path: Path | None = None


@dataclass
class Fault:
    """Why the torque loop ended.

    Attributes:
        code: The bridge's fault code.
        errors: libfranka's error flags set then (the last motion's and the current ones).
        robot_mode: The robot's mode then (None if it could not be read).
        exception: The exception's type and message.
        period: The driver's sequence at the fault.
        time_ns: CLOCK_MONOTONIC at the fault [ns].
    """

    code: int
    errors: list[str]
    robot_mode: str | None
    exception: str
    period: int
    time_ns: int

    def as_dict(self) -> dict[str, object]:
        return {
            "code": self.code,
            "name": FAULT_CODES[self.code],
            "errors": self.errors,
            "robot_mode": self.robot_mode,
            "exception": self.exception,
            "period": self.period,
            "time_monotonic_ns": self.time_ns,
        }


def wind_down_s(watchdog_ms: int) -> float:
    """The longest a stop may take [s]: the watchdog, a sweep across the largest torque range at
    the rate limit, and `WIND_DOWN_MARGIN_S`."""
    sweep_s = 2 * float(TORQUE_LIMITS_NM.max()) / TORQUE_RATE_LIMIT_NM_PER_S
    return watchdog_ms / 1e3 + sweep_s + WIND_DOWN_MARGIN_S


def _answers(sequence: int) -> Callable[[Command], bool]:
    """Whether a command answers the state of `sequence` (or a later one)."""
    return lambda command: command.state_sequence >= sequence


def _hold(q: FloatArray, dq: FloatArray) -> FloatArray:
    """The driver's hold on an arm that compensates its own gravity: joint damping alone."""
    return -HOLD_DAMPING_NMS_PER_RAD * dq


def _external_wrench(state: Any) -> FloatArray | None:
    """The robot's estimate of the external wrench at its end effector, base frame
    (`O_F_ext_hat_K`: the force and moment the surroundings apply), or None where the state
    has none or it is not finite."""
    values = getattr(state, "O_F_ext_hat_K", None)
    if values is None:
        return None
    wrench = _vector(values)
    return wrench if wrench.shape == (6,) and np.isfinite(wrench).all() else None


def _vector(values: Iterable[float]) -> FloatArray:
    return np.array(list(values), dtype=np.float64)


def connect(franka: Any, robot_ip: str, options: FrankaDriverOptions) -> tuple[Any, Any, bool]:
    """Connect to the robot, check (or recover) its mode, set its collision behaviour and load its
    model: (robot, model, whether it was recovered). FrankaStartError says what failed."""
    realtime = franka.RealtimeConfig.kEnforce if options.realtime else franka.RealtimeConfig.kIgnore
    recovered = False
    try:
        robot = franka.Robot(robot_ip, realtime)
        state = robot.read_once()
        mode = state.robot_mode.name
        if mode == "Reflex":
            errors = active_errors(state.last_motion_errors) or active_errors(state.current_errors)
            if not options.recover:
                raise FrankaStartError(
                    f"the Franka at {robot_ip} is in a reflex ({', '.join(errors) or 'no flag'}): "
                    "see to the arm, then clear it in Desk or start again with --recover"
                )
            robot.automatic_error_recovery()
            recovered = True
            mode = robot.read_once().robot_mode.name
        if mode == "UserStopped":
            raise FrankaStartError(f"the Franka at {robot_ip} is user-stopped: release its stop")
        robot.set_collision_behavior(
            list(COLLISION_LOWER_TORQUE_NM),
            list(COLLISION_UPPER_TORQUE_NM),
            list(COLLISION_LOWER_FORCE),
            list(COLLISION_UPPER_FORCE),
        )
        model = robot.load_model()
    except franka_exceptions(franka) as err:
        realtime_hint = is_exception(err, franka, "Realtime")
        hint = " (without a real-time kernel: --no-realtime)" if realtime_hint else ""
        raise FrankaStartError(f"the Franka at {robot_ip}: {err}{hint}") from err
    return robot, model, recovered


class _FrankaDriver:
    """One run of the driver on a connected robot (see the module docstring)."""

    def __init__(self, franka: Any, robot: Any, model: Any, options: FrankaDriverOptions) -> None:
        self.franka = franka
        self.robot = robot
        self.model = model
        self.options = options
        rate_limits = np.full(DOF, TORQUE_RATE_LIMIT_NM_PER_S)
        hello = DriverHello(
            DOF,
            options.watchdog_ms,
            round(PERIOD_S * 1e6),
            TORQUE_LIMITS_NM,
            rate_limits,
            MODEL_NAME,
        )
        self.safety = DriverSafety(
            DOF, PERIOD_S, options.watchdog_ms / 1e3, TORQUE_LIMITS_NM, rate_limits, _hold
        )
        self.link = DriverLink(
            options.controller,
            hello,
            key=options.bridge_key,
            bind_host=options.bind_host,
            on_new_controller=self.safety.follow_new_controller,
        )
        self.sequence = 0
        self.applied: Command | None = None
        self.late_commands = 0
        self.gravity_of_newest_state = 0
        """Commands converted by the newest state's gravity: the one they answer was too old."""
        self.robot_periods_missed = 0
        """Robot periods between two states the driver read (readOnce's duration, robot clock)."""
        self.min_success_rate: float | None = None
        self.fault: Fault | None = None
        self.finished_motion = False
        self._gravity: dict[int, FloatArray] = {}
        self._started_s = time.monotonic()

    def stopping(self, stop: threading.Event) -> bool:
        seconds = self.options.seconds
        return stop.is_set() or (
            seconds is not None and time.monotonic() - self._started_s >= seconds
        )

    def run(self, stop: threading.Event) -> None:
        """Torque control until `stop`, or a fault; after a fault, report it until `stop`."""
        try:
            control = self.robot.start_torque_control()
        except franka_exceptions(self.franka) as err:
            raise FrankaStartError(f"the Franka would not start torque control: {err}") from err
        self._start_from_zero()
        failure: tuple[str, str] | None = None
        try:
            while not self.stopping(stop):
                self._torque_period(control, winding_down=False)
            wind_down = math.ceil(wind_down_s(self.options.watchdog_ms) / PERIOD_S)
            for remaining in range(wind_down, 0, -1):
                if self._torque_period(control, winding_down=True, last=remaining == 1):
                    break
        except Exception as err:  # libfranka's, or the driver's own: either ends the torque loop
            # Only what the exception says is kept: its traceback would keep the ActiveControl
            # alive (a frame's local), and with it libfranka's control lock.
            failure = (self._kind_of(err), f"{type(err).__name__}: {err}")
        # Let go of the ActiveControl before reading the robot again: it holds libfranka's
        # control lock, and `Robot.read_once` refuses to read while it does.
        control = None
        if failure is not None:
            self._take_fault(*failure)
            self._report_fault_until(stop)

    def _start_from_zero(self) -> None:
        """Make zero the torque `DriverSafety` limits the first one from.

        Franka starts torque control from τ_J_d = 0, and a step from it faster than the rate
        limit aborts the motion (a torque discontinuity). `DriverSafety` writes the hold's
        torque in the first period of a run, unlimited (a simulated arm must hold itself up at
        once); Franka's hold is damping, near zero at rest but not zero for an arm in motion.
        So before the first period it is asked once for the hold at rest, which is exactly
        zero, and not written: every torque written is then within the rate limit of the one
        before it, the first of zero."""
        self.safety.torque(time.monotonic_ns(), np.zeros(DOF), np.zeros(DOF))

    def _kind_of(self, err: BaseException) -> str:
        """What failed: "network" (libfranka lost the robot), "franka" (another of libfranka's
        exceptions), or "driver" (the driver's own code)."""
        if is_exception(err, self.franka, "Network"):
            return "network"
        return "franka" if isinstance(err, franka_exceptions(self.franka)) else "driver"

    def _torque_period(self, control: Any, winding_down: bool, last: bool = False) -> bool:
        """One period of torque control; whether it ended the motion: only when winding down,
        once the torque is in the hold or at the `last` period allowed."""
        state, duration = control.readOnce()
        now_s = time.monotonic()
        now_ns = time.monotonic_ns()
        self._count_robot_clock(duration.to_sec(), float(state.control_command_success_rate))
        q, dq = _vector(state.q), _vector(state.dq)
        gravity = _vector(self.model.gravity(state))
        self.sequence += 1
        self._gravity[self.sequence] = gravity
        self._gravity.pop(self.sequence - GRAVITY_MEMORY, None)
        safety = self.safety
        self._send_state(state, q, dq, now_s, now_ns, safety.holding, 0)
        if winding_down:
            self.link.receive(now_s, _answers(self.sequence))  # drained, not taken
            torque = safety.torque(now_ns, q, dq)
            held = np.clip(_hold(q, dq), -TORQUE_LIMITS_NM, TORQUE_LIMITS_NM)
            if last or (safety.holding and np.allclose(torque, held, rtol=0.0, atol=1e-9)):
                command = self.franka.Torques(torque.tolist())
                command.motion_finished = True
                control.writeOnce(command)
                self.finished_motion = True
                return True
        else:
            commands = self.link.receive(now_s + ANSWER_WINDOW * PERIOD_S, _answers(self.sequence))
            taken_ns = time.monotonic_ns()
            answered = False
            for command in commands:
                if safety.offer(self._without_gravity(command, gravity), taken_ns):
                    answered |= command.state_sequence >= self.sequence
            torque = safety.torque(taken_ns, q, dq)
            if not safety.holding:
                self.applied = safety.last_command
                # Following the controller, but on an older command: this state's came late.
                self.late_commands += not answered
        control.writeOnce(self.franka.Torques(torque.tolist()))
        return False

    def _without_gravity(self, command: Command, newest: FloatArray) -> Command:
        """`command` in the robot's terms: its torque less the robot's gravity at the state it
        was computed from (the newest state's, if that one is no longer kept)."""
        gravity = self._gravity.get(command.state_sequence)
        if gravity is None:
            gravity = newest
            self.gravity_of_newest_state += 1
        return command._replace(torque=command.torque - gravity)

    def _count_robot_clock(self, since_last_s: float, success_rate: float) -> None:
        missed = round(since_last_s / PERIOD_S) - 1
        if missed > 0:
            self.robot_periods_missed += missed
        if self.sequence > 0:  # the first state's rate is from before the motion
            low = self.min_success_rate
            self.min_success_rate = success_rate if low is None else min(low, success_rate)

    def _send_state(
        self,
        state: Any,
        q: FloatArray,
        dq: FloatArray,
        now_s: float,
        now_ns: int,
        holding: bool,
        fault: int,
    ) -> None:
        applied = self.applied
        self.link.say_hello(now_s, unanswered=holding and not fault)
        self.link.send_state(
            DriverState(
                self.sequence,
                now_ns,
                0 if applied is None else applied.sequence,
                0 if applied is None else applied.controller_time_ns,
                holding,
                fault,
                q,
                dq,
                _vector(state.tau_J),
                _external_wrench(state),
            ),
            now_s,
        )

    def _take_fault(self, kind: str, exception: str) -> None:
        """Name the fault of an exception of `kind` (`_kind_of`) by the robot's flags and mode,
        read after it."""
        errors: list[str] = []
        mode: str | None = None
        try:
            state = self.robot.read_once()
            errors = sorted(
                set(active_errors(state.last_motion_errors))
                | set(active_errors(state.current_errors))
            )
            mode = state.robot_mode.name
        except franka_exceptions(self.franka):
            pass  # the robot cannot be read: the exception alone says what happened
        if kind == "network" and not errors:
            code = COMMUNICATION
        elif kind == "driver":
            code = DRIVER_ERROR
        else:
            code = fault_code(errors, mode)
        self.fault = Fault(code, errors, mode, exception, self.sequence, time.monotonic_ns())
        self.safety.set_fault(code)
        print(
            f"pds franka-driver: the torque loop ended: {FAULT_CODES[code]} "
            f"({', '.join(errors) or 'no error flag'}; robot mode {mode}): {exception}",
            file=sys.stderr,
            flush=True,
        )

    def _report_fault_until(self, stop: threading.Event) -> None:
        """Send the robot's state with the fault, paced by the robot, until `stop` (or until the
        robot cannot be read any more)."""
        assert self.fault is not None
        code = self.fault.code
        while not self.stopping(stop):
            try:
                state = self.robot.read_once()
            except franka_exceptions(self.franka) as err:
                print(f"pds franka-driver: the robot cannot be read: {err}", file=sys.stderr)
                return
            now_s = time.monotonic()
            now_ns = time.monotonic_ns()
            self.sequence += 1
            self._send_state(state, _vector(state.q), _vector(state.dq), now_s, now_ns, True, code)
            self.link.receive(now_s, _answers(self.sequence))  # drained: no torque to write

    def report(self, robot_ip: str, recovered: bool) -> dict[str, Any]:
        counters = self.safety.counters
        return {
            "model": MODEL_NAME,
            "robot_ip": robot_ip,
            "periods": self.sequence,
            "period_s": PERIOD_S,
            "watchdog_ms": self.options.watchdog_ms,
            "torque_limits_Nm": TORQUE_LIMITS_NM.tolist(),
            "torque_rate_limit_Nm_per_s": TORQUE_RATE_LIMIT_NM_PER_S,
            "hold_damping_Nms_per_rad": HOLD_DAMPING_NMS_PER_RAD.tolist(),
            "collision_behaviour": {
                "lower_torque_Nm": list(COLLISION_LOWER_TORQUE_NM),
                "upper_torque_Nm": list(COLLISION_UPPER_TORQUE_NM),
                "lower_force": list(COLLISION_LOWER_FORCE),
                "upper_force": list(COLLISION_UPPER_FORCE),
            },
            "recovered_at_start": recovered,
            "commands_taken": counters.taken,
            "commands_dropped": dict(counters.dropped),
            "late_commands": self.late_commands,
            "commands_by_newest_gravity": self.gravity_of_newest_state,
            "holding_periods": counters.holding_periods,
            "clipped_torque": counters.clipped_torque,
            "clipped_rate": counters.clipped_rate,
            "max_rate_Nm_per_s": round(counters.max_rate_Nm_per_s, 3),
            "watchdog_trips": len(counters.trips),
            "robot_periods_missed": self.robot_periods_missed,
            "min_control_command_success_rate": self.min_success_rate,
            "fault": None if self.fault is None else self.fault.as_dict(),
            "finished_motion": self.finished_motion,
            "link": self.link.report(),
        }


def run_franka_driver(
    robot_ip: str,
    options: FrankaDriverOptions,
    stop: threading.Event,
    franka: Any = None,
) -> dict[str, Any]:
    """Drive the Franka at `robot_ip` behind the bridge until `stop` (or `options.seconds`);
    the report. `franka` is the pylibfranka module (None: import it), or a test double of it.
    FrankaUnavailableError without pylibfranka; FrankaStartError if the robot cannot be started."""
    franka = load_pylibfranka() if franka is None else franka
    robot, model, recovered = connect(franka, robot_ip, options)
    driver = _FrankaDriver(franka, robot, model, options)
    host, port = driver.link.address
    print(
        f"pds franka-driver: {MODEL_NAME} at {robot_ip}, from {host}:{port}, states to "
        f"{options.controller[0]}:{options.controller[1]} (untested on hardware; "
        + (
            "authenticated)"
            if driver.link.authenticated
            else "NOT authenticated: --no-bridge-auth)"
        ),
        flush=True,
    )
    try:
        driver.run(stop)
    finally:
        driver.link.close()
    return driver.report(robot_ip, recovered)


def main(robot_ip: str, options: FrankaDriverOptions, franka: Any = None) -> int:
    """Run until SIGINT/SIGTERM or `options.seconds`; write the report. Exit code 0, or 1 if
    the robot could not be started or the run ended in a fault."""
    stop = threading.Event()
    previous = {
        signum: signal.signal(signum, lambda *_: stop.set())
        for signum in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        report = run_franka_driver(robot_ip, options, stop, franka)
    except FrankaStartError as err:
        print(f"pds franka-driver: error: {err}", file=sys.stderr)
        return 1
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    text = json.dumps(report, indent=2) + "\n"
    if options.report_path is not None:
        options.report_path.write_text(text)
    fault = report["fault"]
    print(
        f"pds franka-driver: stopped after {report['periods']} periods "
        f"({report['commands_taken']} commands, {report['late_commands']} late, "
        f"{report['watchdog_trips']} watchdog trips, {report['robot_periods_missed']} robot "
        f"periods missed, max torque rate {report['max_rate_Nm_per_s']:g} N·m/s"
        + ("" if fault is None else f"; fault {fault['name']}: {', '.join(fault['errors'])}")
        + ")",
        file=sys.stderr,
    )
    return 0 if fault is None else 1
