"""A test double of pylibfranka 0.21.3 (Franka's Python bindings of libfranka) for the Franka
driver's tests, and the scripted arm behind it.

The classes are pylibfranka's, with the names, methods and parameters of the package's own type
stubs (`pylibfranka/_pylibfranka.pyi`): `Robot`, `ActiveControlBase`, `RobotState`, `Torques`,
`Duration`, `Errors`, `RobotMode`, `RealtimeConfig`, `Model` and the exceptions. The stubs'
unnamed parameters are `arg0`, as pybind11 writes them; the classes the stubs give no
constructor are built by `_make`. test_franka_robot.py checks the double against the stubs of
the installed package (`STUBS`; `test_the_double_follows_the_stubs`).

Behind them a `ScriptedArm` plays the robot as libfranka's sources say it behaves:

- `readOnce` returns the robot's newest state, every millisecond of its clock (it sleeps until
  the next one; `Duration` says how many went by, as `time` differences do);
- `writeOnce` sends a torque; a change faster than Franka's 1000 N·m/s aborts the motion with
  `controller_torque_discontinuity`, as the robot's necessary condition does;
- a fault the script asks for: `readOnce` or `writeOnce` raises (a ControlException naming the
  flags, or a NetworkException), the robot's mode and `last_motion_errors` say why from then on,
  and the ActiveControl is finished: using it again is recorded as misuse;
- `Robot.read_once` refuses (InvalidOperationException) while an unfinished ActiveControl is
  alive: libfranka's control lock.
"""

from __future__ import annotations

import importlib.util
import os
import threading
import time
import types
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

_SPEC = importlib.util.find_spec("pylibfranka")
STUBS = (
    None
    if _SPEC is None or not _SPEC.submodule_search_locations
    else Path(next(iter(_SPEC.submodule_search_locations))) / "_pylibfranka.pyi"
)
HAVE_STUBS = STUBS is not None or bool(os.environ.get("CI"))
"""Whether the stub checks run: pylibfranka is installed, or this is CI, whose install (the
dev extra) has it, so a missing package fails there."""
needs_stubs = pytest.mark.skipif(
    not HAVE_STUBS,
    reason="pylibfranka is not installed (pip install 'pds[franka]'); its type stubs are what "
    "the double is checked against (CI installs it with the dev extra)",
)


PERIOD_S = 1e-3
RATE_LIMIT_NM_PER_S = 1000.0
ERROR_NAMES = (
    "base_acceleration_initialization_timeout",
    "base_acceleration_invalid_reading",
    "cartesian_motion_generator_acceleration_discontinuity",
    "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_joint_acceleration_discontinuity",
    "cartesian_motion_generator_joint_position_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity",
    "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_start_elbow_invalid",
    "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_velocity_limits_violation",
    "cartesian_position_limits_violation",
    "cartesian_position_motion_generator_invalid_frame",
    "cartesian_position_motion_generator_start_pose_invalid",
    "cartesian_reflex",
    "cartesian_spline_motion_generator_violation",
    "cartesian_velocity_profile_safety_violation",
    "cartesian_velocity_violation",
    "communication_constraints_violation",
    "controller_torque_discontinuity",
    "force_control_safety_violation",
    "force_controller_desired_force_tolerance_violation",
    "instability_detected",
    "joint_motion_generator_acceleration_discontinuity",
    "joint_motion_generator_position_limits_violation",
    "joint_motion_generator_velocity_discontinuity",
    "joint_motion_generator_velocity_limits_violation",
    "joint_move_in_wrong_direction",
    "joint_p2p_insufficient_torque_for_planning",
    "joint_position_limits_violation",
    "joint_position_motion_generator_start_pose_invalid",
    "joint_reflex",
    "joint_velocity_violation",
    "joint_via_motion_generator_planning_joint_limit_violation",
    "max_goal_pose_deviation_violation",
    "max_path_pose_deviation_violation",
    "power_limit_violation",
    "self_collision_avoidance_violation",
    "start_elbow_sign_inconsistent",
    "tau_j_range_violation",
)
"""libfranka's 41 error flags (`Errors`' properties in the stubs)."""


def _make(kind: type, **attributes: Any) -> Any:
    """An instance of a class the stubs give no constructor (pybind11: "No constructor
    defined!"), with its attributes set."""
    instance = kind.__new__(kind)
    for name, value in attributes.items():
        setattr(instance, name, value)
    return instance


class FrankaException(Exception):  # noqa: N818 (pylibfranka's names)
    pass


class ControlException(RuntimeError):  # noqa: N818 (pylibfranka's names)
    pass


class NetworkException(RuntimeError):  # noqa: N818 (pylibfranka's names)
    pass


class CommandException(RuntimeError):  # noqa: N818 (pylibfranka's names)
    pass


class InvalidOperationException(RuntimeError):  # noqa: N818 (pylibfranka's names)
    pass


class RealtimeException(RuntimeError):  # noqa: N818 (pylibfranka's names)
    pass


class _Enum:
    """pybind11's enums: members by name, `name` and `value`."""

    _names: ClassVar[tuple[str, ...]] = ()

    def __init__(self, value: int) -> None:
        self._value = int(value)

    @property
    def name(self) -> str:
        return self._names[self._value]

    @property
    def value(self) -> int:
        return self._value

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and other.value == self._value  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash((type(self).__name__, self._value))

    def __repr__(self) -> str:
        return f"<{type(self).__name__}.{self.name}: {self._value}>"


class RobotMode(_Enum):
    _names = ("Other", "Idle", "Move", "Guiding", "Reflex", "UserStopped", "AutomaticErrorRecovery")
    Other: ClassVar[RobotMode]
    Idle: ClassVar[RobotMode]
    Move: ClassVar[RobotMode]
    Guiding: ClassVar[RobotMode]
    Reflex: ClassVar[RobotMode]
    UserStopped: ClassVar[RobotMode]
    AutomaticErrorRecovery: ClassVar[RobotMode]


class RealtimeConfig(_Enum):
    _names = ("kEnforce", "kIgnore")
    kEnforce: ClassVar[RealtimeConfig]
    kIgnore: ClassVar[RealtimeConfig]


for _kind in (RobotMode, RealtimeConfig):
    for _value, _name in enumerate(_kind._names):
        setattr(_kind, _name, _kind(_value))


class Errors:
    """libfranka's error flags: a boolean property each (added below), true if set."""

    def __init__(self) -> None:
        self._set: frozenset[str] = frozenset()

    def __bool__(self) -> bool:
        return bool(self._set)

    def __str__(self) -> str:
        return "[" + ", ".join(f'"{name}"' for name in sorted(self._set)) + "]"


def _flag(name: str) -> property:
    return property(lambda errors: name in errors._set)


for _error in ERROR_NAMES:
    setattr(Errors, _error, _flag(_error))


def errors_with(names: Sequence[str]) -> Errors:
    """An `Errors` with these flags set."""
    unknown = set(names) - set(ERROR_NAMES)
    assert not unknown, f"not libfranka's error flags: {unknown}"
    errors = Errors()
    errors._set = frozenset(names)
    return errors


class Duration:
    def to_sec(self) -> float:
        return float(self._seconds)  # type: ignore[attr-defined]


class RobotState:
    q: list[float]
    dq: list[float]
    tau_J: list[float]
    O_F_ext_hat_K: list[float]
    control_command_success_rate: float
    current_errors: Errors
    last_motion_errors: Errors
    robot_mode: RobotMode
    time: Duration


class Torques:
    tau_J: list[float]
    motion_finished: bool

    def __init__(self, arg0: Sequence[float]) -> None:
        values = [float(value) for value in arg0]
        if len(values) != 7:
            raise TypeError(f"Torques: 7 values, got {len(values)}")
        if not np.isfinite(values).all():
            raise ValueError("Commanded values must be finite.")  # libfranka's checkFinite
        self.tau_J = values
        self.motion_finished = False


class Model:
    def gravity(self, arg0: RobotState) -> list[float]:
        return [float(value) for value in self._arm.gravity(np.asarray(arg0.q))]  # type: ignore[attr-defined]

    def coriolis(self, arg0: RobotState) -> list[float]:
        return [0.0] * 7


class ActiveControlBase:
    def readOnce(self) -> tuple[RobotState, Duration]:
        return self._arm.read_in_control(self)  # type: ignore[attr-defined,no-any-return]

    def writeOnce(self, arg0: Torques) -> None:
        self._arm.write_in_control(self, arg0)  # type: ignore[attr-defined]


class Robot:
    _arm: ClassVar[ScriptedArm]

    def __init__(
        self, robot_ip_address: str, realtime_config: RealtimeConfig = RealtimeConfig.kEnforce
    ) -> None:
        arm = self._arm
        arm.connected_to = robot_ip_address
        arm.realtime_config = realtime_config
        if arm.refuse_connection:
            raise NetworkException(
                "libfranka: Connection to FCI refused. Please install FCI feature or enable FCI "
                "mode in Desk."
            )

    def read_once(self) -> RobotState:
        return self._arm.read_outside_control()

    def set_collision_behavior(
        self,
        lower_torque_thresholds: Sequence[float],
        upper_torque_thresholds: Sequence[float],
        lower_force_thresholds: Sequence[float],
        upper_force_thresholds: Sequence[float],
    ) -> None:
        lengths = [len(values) for values in (lower_torque_thresholds, upper_torque_thresholds)]
        lengths += [len(values) for values in (lower_force_thresholds, upper_force_thresholds)]
        assert lengths == [7, 7, 6, 6], lengths
        self._arm.collision_behaviour = tuple(
            list(map(float, values))
            for values in (
                lower_torque_thresholds,
                upper_torque_thresholds,
                lower_force_thresholds,
                upper_force_thresholds,
            )
        )

    def load_model(self) -> Model:
        return _make(Model, _arm=self._arm)  # type: ignore[no-any-return]

    def start_torque_control(self) -> ActiveControlBase:
        return self._arm.start_control()

    def automatic_error_recovery(self) -> None:
        self._arm.recover()

    def stop(self) -> None:
        self._arm.stops += 1


def _default_gravity(q: np.ndarray) -> np.ndarray:
    """The double's g(q): joint-torque magnitudes of a Panda's (tens of N·m on the shoulder)."""
    return np.array([0.0, 30.0, 0.0, 15.0, 0.0, 2.0, 0.0]) * np.sin(q) + np.array(
        [0.0, 0.0, 0.0, -5.0, 0.0, 1.0, 0.0]
    )


@dataclass
class Written:
    """One torque the driver wrote."""

    period: int
    tau: np.ndarray
    motion_finished: bool
    at_s: float
    """CLOCK_MONOTONIC when written [s]."""


@dataclass
class ScriptedArm:
    """The robot behind the double (see the module docstring).

    Attributes:
        stop: Set after `periods` states were read (the driver's stop request).
        periods: States read before `stop` is set.
        q0: Joint positions at period 0 [rad].
        velocity: Joint velocities [rad/s]: q moves by velocity × 1 ms a period.
        gravity: The robot's g(q) [N·m] (its model's).
        start_mode: The robot's mode when the driver connects.
        fault_at: The period (1-based count of readOnce) whose call fails (None: never).
        fault_in: "readOnce" or "writeOnce": which call fails.
        fault_errors: The flags the failure sets in `last_motion_errors`.
        fault_mode: The robot's mode after the failure.
        fault_exception: "ControlException" or "NetworkException".
        refuse_connection: `Robot(ip)` fails as with no FCI at that address.
        external_wrench: The robot's external-wrench estimate in every state (O_F_ext_hat_K).
    """

    stop: threading.Event
    periods: int
    q0: np.ndarray = field(default_factory=lambda: np.linspace(-0.4, 0.4, 7))
    velocity: np.ndarray = field(default_factory=lambda: np.full(7, 0.2))
    gravity: Callable[[np.ndarray], np.ndarray] = _default_gravity
    start_mode: str = "Idle"
    fault_at: int | None = None
    fault_in: str = "readOnce"
    fault_errors: tuple[str, ...] = ()
    fault_mode: str = "Reflex"
    fault_exception: str = "ControlException"
    refuse_connection: bool = False
    external_wrench: np.ndarray = field(
        default_factory=lambda: np.array([1.5, -2.0, 12.0, 0.1, 0.2, -0.3])
    )
    # What the driver did:
    connected_to: str | None = None
    realtime_config: RealtimeConfig | None = None
    collision_behaviour: tuple[list[float], ...] | None = None
    recoveries: int = 0
    stops: int = 0
    written: list[Written] = field(default_factory=list)
    reads: int = 0
    """States read in torque control (readOnce)."""
    reads_outside: int = 0
    """States read with Robot.read_once."""
    missed_writes: int = 0
    """readOnce called again before a writeOnce answered the last state."""
    misuse: list[str] = field(default_factory=list)
    """Calls libfranka would refuse or that would hang (an ActiveControl used after its end)."""
    read_times: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.mode = self.start_mode
        self.last_motion_errors: tuple[str, ...] = ()
        self._control: weakref.ReferenceType[ActiveControlBase] | None = None
        self._control_finished = True
        self._started = False
        self._origin_s = time.monotonic()
        self._tick = 0
        self._last_read_tick: int | None = None
        self._answered = True
        self._last_tau: np.ndarray | None = None

    def module(self) -> types.SimpleNamespace:
        """The double, as the driver sees pylibfranka."""
        robot = type("Robot", (Robot,), {"_arm": self})
        return types.SimpleNamespace(
            ActiveControlBase=ActiveControlBase,
            CommandException=CommandException,
            ControlException=ControlException,
            Duration=Duration,
            Errors=Errors,
            FrankaException=FrankaException,
            InvalidOperationException=InvalidOperationException,
            Model=Model,
            NetworkException=NetworkException,
            RealtimeConfig=RealtimeConfig,
            RealtimeException=RealtimeException,
            Robot=robot,
            RobotMode=RobotMode,
            RobotState=RobotState,
            Torques=Torques,
        )

    # The robot's clock and states.

    def _next_tick(self) -> tuple[int, float]:
        """Wait for the robot's next state; its tick and the robot time since the last read."""
        now = time.monotonic()
        tick = int((now - self._origin_s) / PERIOD_S)
        if tick <= self._tick:
            time.sleep(max(0.0, self._origin_s + (self._tick + 1) * PERIOD_S - now))
            tick = self._tick + 1
        previous = self._tick if self._last_read_tick is None else self._last_read_tick
        self._tick = self._last_read_tick = tick
        return tick, (tick - previous) * PERIOD_S

    def q_at(self, tick: int) -> np.ndarray:
        return self.q0 + self.velocity * tick * PERIOD_S

    def _state(self, tick: int) -> RobotState:
        q = self.q_at(tick)
        tau = self.gravity(q) + (np.zeros(7) if self._last_tau is None else self._last_tau)
        return _make(  # type: ignore[no-any-return]
            RobotState,
            q=q.tolist(),
            dq=self.velocity.tolist(),
            tau_J=tau.tolist(),
            O_F_ext_hat_K=self.external_wrench.tolist(),
            control_command_success_rate=1.0,
            current_errors=Errors(),
            last_motion_errors=errors_with(self.last_motion_errors),
            robot_mode=getattr(RobotMode, self.mode),
            time=_make(Duration, _seconds=tick * PERIOD_S),
        )

    def _stop_when_done(self) -> None:
        if self.reads + self.reads_outside >= self.periods:
            self.stop.set()

    # Robot.

    def read_outside_control(self) -> RobotState:
        control = None if self._control is None else self._control()
        if control is not None and not self._control_finished:
            raise InvalidOperationException(
                "libfranka robot: Cannot perform this operation while another control or read "
                "operation is running."
            )
        tick, _ = self._next_tick()
        if self._started:  # the reads after a motion, not the driver's look before it
            self.reads_outside += 1
            self._stop_when_done()
        return self._state(tick)

    def start_control(self) -> ActiveControlBase:
        alive = self._control is not None and self._control() is not None
        if alive and not self._control_finished:
            raise ControlException("libfranka robot: Attempted to start multiple motions!")
        if self.mode != "Idle":
            raise ControlException(f"libfranka robot: cannot start a motion in {self.mode} mode")
        control = _make(ActiveControlBase, _arm=self)
        self._started = True
        self._control = weakref.ref(control)
        self._control_finished = False
        self.mode = "Move"
        self._last_read_tick = None
        self._answered = True
        return control  # type: ignore[no-any-return]

    def recover(self) -> None:
        self.recoveries += 1
        if self.mode == "Reflex":
            self.mode = "Idle"
            self.last_motion_errors = ()

    # ActiveControl.

    def _fail(self) -> None:
        """The scripted failure: the robot stops the motion and says why."""
        self.mode = self.fault_mode
        self.last_motion_errors = self.fault_errors
        self._control_finished = True
        names = ", ".join(f'"{name}"' for name in self.fault_errors)
        if self.fault_exception == "NetworkException":
            raise NetworkException("libfranka: UDP receive: Timeout")
        raise ControlException(f"Motion aborted by reflex! [{names}]")

    def _usable(self, control: ActiveControlBase, call: str) -> bool:
        if self._control is None or self._control() is not control or self._control_finished:
            self.misuse.append(f"{call} after the motion ended")
            return False
        return True

    def read_in_control(self, control: ActiveControlBase) -> tuple[RobotState, Duration]:
        if not self._usable(control, "readOnce"):
            raise ControlException("readOnce after the motion ended (libfranka would block)")
        if not self._answered:
            self.missed_writes += 1
        tick, since = self._next_tick()
        self.reads += 1
        self.read_times.append(time.monotonic())
        if self.fault_at == self.reads and self.fault_in == "readOnce":
            self._fail()
        self._answered = False
        self._stop_when_done()
        return self._state(tick), _make(Duration, _seconds=since)

    def write_in_control(self, control: ActiveControlBase, command: Torques) -> None:
        if not self._usable(control, "writeOnce"):
            raise ControlException("writeOnce must not be called after the motion has finished.")
        if self.fault_at == self.reads and self.fault_in == "writeOnce":
            self._fail()
        tau = np.array(command.tau_J)
        previous = np.zeros(7) if self._last_tau is None else self._last_tau
        if np.abs(tau - previous).max() > RATE_LIMIT_NM_PER_S * PERIOD_S:
            self.mode = "Reflex"
            self.last_motion_errors = ("controller_torque_discontinuity",)
            self._control_finished = True
            self.misuse.append(f"a torque step of {np.abs(tau - previous).max():.3f} N·m")
            raise ControlException('Motion aborted by reflex! ["controller_torque_discontinuity"]')
        self.written.append(Written(self.reads, tau, command.motion_finished, time.monotonic()))
        self._last_tau = tau
        self._answered = True
        if command.motion_finished:
            self._control_finished = True
            self.mode = "Idle"
