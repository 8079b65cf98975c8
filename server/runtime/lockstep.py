"""Lockstep simulation: controller and simulator advance together, one period per tick, as fast
as the machine allows and deterministically (same inputs, same run).

One tick (DESIGN.md): read state → kinematics and dynamics → controller (DS, damping, tank,
torque mapping, limits) → audit → external force → write torques → step the simulator.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from pds.protocol.commands import SWITCH_WAIT_S
from pds.protocol.force_profile import ForceProfile
from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec
from pds.server.control import tick_kernel
from pds.server.control.baseline_impedance import BaselineImpedanceController
from pds.server.control.change_queue import ChangeQueue
from pds.server.control.control_loop import Change, ControlLoop
from pds.server.control.curves import integrate_curve
from pds.server.control.ds_sanity import sanity_warnings
from pds.server.control.dynamical_system import FloatArray
from pds.server.control.energy_audit import TOLERANCE_RULE
from pds.server.control.factory import build_controller, build_task_ds
from pds.server.control.passive_ds import PassiveDSController
from pds.server.control.robot_model import RobotKinematics, RobotModel
from pds.server.control.rotations import quaternions_wxyz
from pds.server.control.start_pose import start_configuration
from pds.server.control.switching import carries_motion
from pds.server.runtime.independent_audit import (
    INDEPENDENT_COLUMNS,
    Segment,
    audit_independently,
)
from pds.sim_backend.backend import Backend, DisturbancePort

ProgressCallback = Callable[[float, float], None]
"""Called with (simulated time [s], total time [s]) about once per wall-clock second."""


class Column(NamedTuple):
    """One logged quantity: name, unit and width (1 for scalars)."""

    name: str
    unit: str
    width: int
    description: str


def run_columns(dof: int) -> tuple[Column, ...]:
    """The per-tick quantities of a run log, in order."""
    return (
        Column("time", "s", 1, "simulation time"),
        Column("q", "rad", dof, "joint positions"),
        Column("dq", "rad/s", dof, "joint velocities"),
        Column("tau", "N*m", dof, "applied joint torques (after limits)"),
        Column("tau_command", "N*m", dof, "joint torques the controller asked for, before limits"),
        Column(
            "tau_ext",
            "N*m",
            dof,
            "joint torques of the external force (the disturbance's, or the virtual port's)",
        ),
        Column(
            "tau_virtual",
            "N*m",
            dof,
            "joint torques of the virtual force port, J^T F, included in the torque written (0 "
            "for a physical push)",
        ),
        Column("ee_position", "m", 3, "end-effector position, world"),
        Column("ee_quaternion_wxyz", "1", 4, "end-effector orientation, world (w, x, y, z)"),
        Column("ee_velocity", "m/s", 3, "end-effector velocity, world"),
        Column("ds_velocity", "m/s", 3, "DS velocity f(x) at the end effector"),
        Column("command_force", "N", 3, "commanded end-effector force, world"),
        Column("external_force", "N", 3, "external (virtual human) force, world"),
        Column("reference_position", "m", 3, "baseline reference x_d (NaN for passive DS)"),
        Column("kinetic", "J", 1, "kinetic energy 1/2 dq^T M dq"),
        Column(
            "potential",
            "J",
            1,
            "controller potential: lambda_1 V_C (passive DS) or the baseline spring, plus the "
            "posture and orientation springs and the workspace walls",
        ),
        Column("tank", "J", 1, "tank level s"),
        Column("storage", "J", 1, "storage W = kinetic + potential + tank"),
        Column("supplied", "J", 1, "cumulative energy supplied through the force port"),
        Column("dissipated", "J", 1, "cumulative energy dissipated by the controller"),
        Column(
            "friction_dissipated",
            "J",
            1,
            "cumulative energy dissipated by the simulated arm's joint friction, metered (0 "
            "without friction)",
        ),
        Column("generated", "J", 1, "cumulative energy generated without a tank to pay it"),
        Column("tank_deficit", "J", 1, "cumulative energy the tank owed but could not pay"),
        Column(
            "residual",
            "J",
            1,
            "passivity residual W(t) - W(0) - supplied(t) + friction_dissipated(t)",
        ),
        Column(
            "residual_drawup",
            "J",
            1,
            "largest rise of the residual over any interval up to t: max over t0 <= t1 <= t of "
            "residual(t1) - residual(t0)",
        ),
        Column("alpha", "1", 1, "tank fill gate alpha"),
        Column("beta_s", "1", 1, "tank gate beta_s"),
        Column("beta_r", "1", 1, "non-conservative gate beta_R"),
        Column("z", "m^2/s^2", 1, "z = dx^T f_R"),
        Column("lambda_1", "N*s/m", 1, "lambda_1 in force (NaN for the baseline)"),
        Column(
            "damping_force",
            "N",
            3,
            "the DS damping force -D(f) dx of the tick as applied, world (NaN for the baseline)",
        ),
        Column(
            "saturation_scale",
            "1",
            1,
            "the share of the non-gravity command the torque limits let through (1: none)",
        ),
        Column(
            "dissipative_torque",
            "N*m",
            dof,
            "the other damping (orientation, nullspace, overspeed) as applied",
        ),
        Column(
            "posture_routed_torque",
            "N*m",
            dof,
            "the posture spring's nullspace projection as applied, paid from the tank (0 without)",
        ),
        Column("posture_share", "1", 1, "the share beta_s/beta_R of its work the tank paid"),
        Column(
            "tau_constraint",
            "N*m",
            dof,
            "joint torque of the simulator's joint-limit constraints (not the joint friction, "
            "not the contacts) over the step that follows (its last RK4 stage; NaN for a "
            "backend that cannot tell)",
        ),
        Column(
            "contact_supplied",
            "J",
            1,
            "cumulative work the simulated arm's contacts with its surroundings did on it, "
            "metered by the simulator (part of supplied; 0 without contact)",
        ),
        Column(
            "tau_friction",
            "N*m",
            dof,
            "mean joint torque of the simulated arm's joint friction over the step that follows, "
            "from the simulator's friction forces at its two ends (0 without friction)",
        ),
        Column(
            "contact_wrench",
            "N, N*m",
            6,
            "the surroundings' wrench on the arm through contact as the robot senses it, world, "
            "about the end effector (the simulator's contact forces; NaN where it cannot tell)",
        ),
        Column(
            "contact_force_term",
            "N",
            3,
            "a contact task's normal force term gamma(d) (F_d + F_i) (-n), before the tank's "
            "gate, world (NaN without a contact task)",
        ),
        Column(
            "normal_force",
            "N",
            1,
            "the sensed normal force n^T f_env on the contact task's surface (NaN without one)",
        ),
        Column(
            "normal_force_desired",
            "N",
            1,
            "what the force term asks of the contact, gamma(d) (F_d + F_i) (NaN without one)",
        ),
        Column("sim_kinetic", "J", 1, "kinetic energy by the simulator's own model"),
        Column("sim_potential", "J", 1, "gravity potential by the simulator's own model"),
        *(Column(name, "J", 1, description) for name, description in INDEPENDENT_COLUMNS),
    )


@dataclass
class RunLog:
    """Per-tick arrays of a run, keyed by column name; shape (ticks,) or (ticks, width).

    The arrays are views into one table of shape (ticks, Σ width), so that quantities laid out
    next to each other in it can be written for a tick with one assignment (see `block`).
    """

    columns: tuple[Column, ...]
    table: FloatArray
    data: dict[str, FloatArray] = field(default_factory=dict)
    _spans: dict[str, tuple[int, int]] = field(default_factory=dict, repr=False)

    @classmethod
    def allocate(cls, dof: int, ticks: int, leading: tuple[str, ...] = ()) -> RunLog:
        """NaN-filled arrays; the table holds the columns named in `leading` first, in that
        order, then the others in log order."""
        columns = run_columns(dof)
        width = {c.name: c.width for c in columns}
        order = [*leading, *(c.name for c in columns if c.name not in leading)]
        table = np.full((ticks, sum(width.values())), np.nan)
        data: dict[str, FloatArray] = {}
        spans: dict[str, tuple[int, int]] = {}
        start = 0
        for name in order:
            stop = start + width[name]
            data[name] = table[:, start] if width[name] == 1 else table[:, start:stop]
            spans[name] = (start, stop)
            start = stop
        return cls(columns, table, data, spans)

    def block(self, names: tuple[str, ...]) -> FloatArray:
        """The (ticks, Σ width) view of the table holding `names`, which must lie side by side
        in it in that order (as `allocate` lays out its `leading` names)."""
        spans = [self._spans[name] for name in names]
        if any(stop != start for (_, stop), (start, _) in pairwise(spans)):
            raise ValueError(f"columns {names} do not lie side by side in the table")
        return self.table[:, spans[0][0] : spans[-1][1]]

    def truncate(self, ticks: int) -> None:
        """Keep the first `ticks` rows (a run stopped early)."""
        self.table = self.table[:ticks]
        self.data = {name: values[:ticks] for name, values in self.data.items()}


# The quantities every tick logs, and the passive-DS gates, side by side in the log's table so
# that a tick writes each group with one assignment; the audit sample's fields are in the middle.
_TICK_COLUMNS = (
    "time",
    "q",
    "dq",
    "tau",
    "tau_ext",
    "ee_position",
    "ee_velocity",
    "command_force",
    "external_force",
    "kinetic",
    "potential",
    "tank",
    "storage",
    "supplied",
    "dissipated",
    "friction_dissipated",
    "generated",
    "tank_deficit",
    "residual",
    "residual_drawup",
    "tau_command",
    "tau_virtual",
    "saturation_scale",
    "dissipative_torque",
    "posture_routed_torque",
    "posture_share",
    "ds_velocity",
)
_GATE_COLUMNS = ("alpha", "beta_s", "beta_r", "z", "lambda_1", "damping_force")


class TickTimings(NamedTuple):
    """Per-tick wall-clock durations of a lockstep run [ns], for benchmarks.

    Attributes:
        controller_ns: Robot model (pinocchio kinematics and dynamics) + controller (DS, damping,
            tank, torque mapping, limits), (ticks,).
        step_ns: The backend's write + step, (ticks,).
        tick_ns: The whole tick, audit and logging included, (ticks,).
    """

    controller_ns: NDArray[np.int64]
    step_ns: NDArray[np.int64]
    tick_ns: NDArray[np.int64]


class RunResult(NamedTuple):
    """What a lockstep run produced."""

    log: RunLog
    summary: dict[str, Any]
    nominal_curve: FloatArray
    timings: TickTimings | None = None


class TaskChange(NamedTuple):
    """A task switch or gain change asked for mid-run: from `time_s` on, the run switches to
    `task` as soon as the tank can pay it, as the 1 kHz node does (or refuses it after
    SWITCH_WAIT_S)."""

    time_s: float
    task: TaskSpec


def _joint_limit_figures(
    q: FloatArray, constraint_torque: FloatArray, robot: RobotModel
) -> dict[str, float | int]:
    """How close the run came to the joint limits, and what the simulator's constraints did."""
    margin = np.minimum(q - robot.q_min, robot.q_max - q)
    work = np.sum(constraint_torque[:-1] * np.diff(q, axis=0), axis=1)
    return {
        "min_joint_limit_margin_rad": float(np.min(margin)) if margin.size else float("nan"),
        "constraint_active_ticks": int(np.count_nonzero(np.any(constraint_torque != 0.0, axis=1))),
        "constraint_work_J": float(np.sum(work)),
        "constraint_work_positive_J": float(np.sum(np.maximum(work, 0.0))),
    }


def run_lockstep(
    task: TaskSpec,
    perturbation: PerturbationFile,
    seconds: float,
    backend: Backend,
    robot: RobotModel,
    progress: ProgressCallback | None = None,
    measure: bool = False,
    observe: Callable[[int], None] | None = None,
    changes: Sequence[TaskChange] = (),
) -> RunResult:
    """Run `task` for `seconds` of simulated time under the scripted external forces, and
    the task switches and gain changes of `changes` (in time order).

    With `measure`, each tick's parts are timed (a few hundred ns of overhead per tick).
    `observe(k)`, if given, is called after tick k's step, to read what the log does not hold
    (an experiment's contact forces, say) from the backend.
    """
    period = backend.period_s
    ticks = round(seconds / period)
    forces = ForceProfile(perturbation)
    virtual = perturbation.port == "virtual"
    if not virtual and perturbation.profiles and not isinstance(backend, DisturbancePort):
        raise ValueError(
            "the perturbation pushes the arm physically (port: physical), and this backend "
            "cannot: give it port: virtual"
        )
    disturbance = backend if isinstance(backend, DisturbancePort) else None

    def virtual_force(
        kin: RobotKinematics, _q: FloatArray, _dq: FloatArray, time_s: float
    ) -> FloatArray:
        return forces.wrench(time_s, kin.position, kin.linear_velocity)

    loop = ControlLoop(
        robot, task, period, virtual_port=virtual_force if virtual else None, contain_faults=False
    )
    backend.reset(start_configuration(robot, task.start))
    log = RunLog.allocate(robot.dof, ticks, leading=_TICK_COLUMNS + _GATE_COLUMNS)
    columns = log.data
    tick_rows = log.block(_TICK_COLUMNS)
    gate_rows = log.block(_GATE_COLUMNS)
    friction_rows = columns["tau_friction"]
    friction_rows[:] = 0.0  # written only on the ticks of an arm with friction
    contact_work = np.zeros(ticks)  # the work of each step, on the steps with a contact
    segments = [Segment(0, task, False)]
    queue: ChangeQueue[TaskChange] = ChangeQueue(SWITCH_WAIT_S)
    for asked_change in sorted(changes, key=lambda c: c.time_s):
        queue.submit(asked_change, asked_change.time_s)
    # The pending change, built once: it may wait several ticks for the tank.
    trying: tuple[TaskChange, Change] | None = None
    change_outcomes: list[dict[str, Any]] = []
    no_torque = np.zeros(robot.dof)
    no_wrench = np.zeros(6)
    no_routing = (no_torque, 1.0)
    rotations = np.empty((ticks, 3, 3))
    pushing = False

    clipped_ticks = 0
    clock = time.perf_counter_ns
    controller_ns = np.zeros(ticks if measure else 0, dtype=np.int64)
    step_ns = np.zeros_like(controller_ns)
    tick_ns = np.zeros_like(controller_ns)
    wall_start = time.perf_counter()
    next_report = wall_start + 1.0
    for k in range(ticks):
        t_start = clock()
        # Tick time is k·period exactly: the simulator's accumulated clock drifts by rounding,
        # which would shift force windows by a tick.
        time_s = k * period
        state = backend.read_state()
        asked = queue.due(time_s)
        if asked is not None and (trying is None or trying[0] is not asked):
            built = build_controller(asked.task, robot.joint_limits, period)
            trying = (
                asked,
                Change("task", asked.task, built, carries_motion(loop.task, asked.task)),
            )
        change = trying[1] if asked is not None and trying is not None else None
        previous = loop.controller
        record = loop.step(state, time_s, change)
        t_controller = clock()
        if asked is not None and change is not None and record.attempt is not None:
            if record.attempt.made:
                queue.made()
                previous_lambda_1 = (
                    previous.lambda_1 if isinstance(previous, PassiveDSController) else math.nan
                )
                segments.append(Segment(k, asked.task, change.carries_motion, previous_lambda_1))
                change_outcomes.append(
                    {"asked_s": asked.time_s, "made_s": time_s, "cost_J": record.attempt.cost_J}
                )
            elif queue.expired(time_s) is not None:
                change_outcomes.append(
                    {"asked_s": asked.time_s, "made_s": None, "cost_J": record.attempt.cost_J}
                )
        controller = loop.controller
        kin, command = record.kin, record.command
        if command is None:
            raise RuntimeError("the controller left the running mode in a lockstep run")
        t_step = clock()
        backend.write_torques(record.torque)
        if virtual:
            wrench = no_wrench if record.virtual_wrench is None else record.virtual_wrench
            external = no_torque if record.virtual_torque is None else record.virtual_torque
        else:
            wrench = forces.wrench(time_s, kin.position, kin.linear_velocity)
            external = no_torque
            # np.count_nonzero: wrench.any()'s answer without its Python wrapper.
            if disturbance is not None and (pushing or np.count_nonzero(wrench)):
                # A zero wrench after a zero one changes nothing: most ticks have no push.
                disturbance.apply_disturbance_wrench(wrench)
                external = disturbance.disturbance_joint_torque()
                pushing = bool(np.count_nonzero(wrench))
        t_written = clock()

        dissipative = controller.dissipative_torque
        routed = controller.routed_posture or no_routing
        # One call writes the row (tick_kernel: compiled, or numpy's concatenate).
        tick_kernel.pack_row(
            tick_rows[k],
            time_s,
            state.q,
            state.dq,
            record.controller_torque,
            external,
            kin.position,
            kin.linear_velocity,
            command.force,
            wrench[:3],
            record.sample,
            command.unlimited,
            no_torque if record.virtual_torque is None else record.virtual_torque,
            controller.last_saturation_scale,
            no_torque if dissipative is None else dissipative,
            routed[0],
            routed[1],
            record.ds_velocity,
        )
        rotations[k] = kin.rotation
        if isinstance(controller, PassiveDSController):
            gates = controller.last_gates
            scale = controller.last_saturation_scale
            dx, dy, dz = controller.last_damping_force_components
            # One row assignment of floats: the same products as scale · last_damping_force.
            gate_rows[k] = (
                gates.alpha,
                gates.beta_s,
                gates.beta_r,
                controller.last_z,
                controller.lambda_1,
                scale * dx,
                scale * dy,
                scale * dz,
            )
        elif (
            isinstance(controller, BaselineImpedanceController) and controller.reference is not None
        ):
            columns["reference_position"][k] = controller.reference
        clipped_ticks += command.clipped
        contact_term = controller.contact
        if contact_term is not None:
            columns["contact_force_term"][k] = contact_term.last_force
            columns["normal_force"][k] = contact_term.measured_normal_N
            columns["normal_force_desired"][k] = contact_term.desired_normal_N
        sensed = state.external_wrench
        if sensed is not None:
            columns["contact_wrench"][k] = sensed

        t_before_step = clock()
        backend.step()
        constraint = backend.constraint_torque()
        columns["tau_constraint"][k] = np.nan if constraint is None else constraint
        friction = backend.friction_torque()
        if friction is not None:
            friction_rows[k] = friction
        contact = backend.contact_work_J()
        if contact is not None:
            contact_work[k] = contact
        if observe is not None:
            observe(k)
        if measure:
            t_end = clock()
            controller_ns[k] = t_controller - t_start
            step_ns[k] = (t_written - t_step) + (t_end - t_before_step)
            tick_ns[k] = t_end - t_start
        if progress is not None and (k & 0xFF) == 0:
            now = time.perf_counter()
            if now >= next_report:
                progress(time_s, seconds)
                next_report = now + 1.0
    wall_time = time.perf_counter() - wall_start
    columns["ee_quaternion_wxyz"][:] = quaternions_wxyz(rotations)

    # The nominal curve is made outside the loop: it is for the figure only.
    controller, audit = loop.controller, loop.audit
    ds = controller.ds
    x0 = columns["ee_position"][0]
    nominal = integrate_curve(build_task_ds(task), x0, seconds, dt=0.01)
    final_error = ds.distance_to_goal(columns["ee_position"][-1])
    # Tick k's row holds the work up to its state: step k's lands on row k + 1.
    columns["contact_supplied"][0] = 0.0
    np.cumsum(contact_work[:-1], out=columns["contact_supplied"][1:])
    contact_work = contact_work[:-1]  # the last step's has no logged state to end on
    # The simulator's own kinematics and energies at every logged state, for the independent
    # audit: computed after the run, on the simulator's scratch data.
    simulator = backend.audit_kinematics(columns["q"], columns["dq"])
    if simulator is not None:
        columns["sim_kinetic"][:] = simulator.kinetic_J
        columns["sim_potential"][:] = simulator.gravity_potential_J
    independent_columns, independent, independent_verdict = audit_independently(
        segments, columns, audit.tolerance_J, simulator
    )
    for name, values in independent_columns.items():
        columns[name][:] = values
    ledger = audit.verdict
    reasons = ledger.reasons + independent_verdict.reasons
    joint_limits = _joint_limit_figures(columns["q"], columns["tau_constraint"], robot)
    summary: dict[str, Any] = {
        "task": task.name,
        "controller": task.controller.type,
        "robot_model": robot.name,
        "ticks": ticks,
        "period_s": period,
        "simulated_s": ticks * period,
        "wall_time_s": wall_time,
        "realtime_factor": ticks * period / max(wall_time, 1e-9),
        "max_passivity_residual_J": audit.max_residual_J,
        "max_residual_drawup_J": audit.max_drawup_J,
        "passivity_tolerance_J": audit.tolerance_J,
        "passivity_tolerance_rule": TOLERANCE_RULE,
        "passive": not reasons,
        "verdict_reasons": list(reasons),
        "ledger_passive": ledger.passive,
        "independent_passive": independent_verdict.passive,
        "initial_storage_J": audit.initial_storage_J,
        "energy_supplied_J": float(columns["supplied"][-1]),
        "energy_entered_J": audit.entered_J,
        "energy_dissipated_J": float(columns["dissipated"][-1]),
        "friction_dissipated_J": audit.friction_dissipated_J,
        "friction_positive_work_J": audit.friction_positive_work_J,
        "energy_generated_J": float(columns["generated"][-1]),
        "tank_deficit_J": float(columns["tank_deficit"][-1]),
        "tank_min_J": float(np.min(columns["tank"])),
        "tank_max_J": float(np.max(columns["tank"])),
        "tank_capacity_J": controller.tank_capacity_J,
        "final_position_error_m": final_error,
        "attractor_m": [float(v) for v in ds.attractor],
        "final_speed_m_per_s": float(np.linalg.norm(columns["ee_velocity"][-1])),
        "perturbation_end_s": forces.end_time_s,
        "torque_limited_ticks": clipped_ticks,
        "rate_limit_yield_ticks": controller.rate_limit_yields,
        "changes": change_outcomes,
        "model_warnings": sanity_warnings(task),
        **joint_limits,
        "contact_ticks": int(np.count_nonzero(contact_work)),
        "contact_work_J": float(np.sum(contact_work)),
        "contact_positive_work_J": float(np.sum(np.maximum(contact_work, 0.0))),
        **independent,
    }
    timings = TickTimings(controller_ns, step_ns, tick_ns) if measure else None
    return RunResult(log=log, summary=summary, nominal_curve=nominal, timings=timings)
