"""A second energy audit of a run that takes no number from the controller's bookkeeping after
t = 0, computed from the run log once the run is over.

The ledger's audit (`energy_audit`) uses the controller's own potential and tank: for a tanked
controller its residual is an identity of the ledger (`closure_gap` below is that identity). This
one recomputes each term from what the robot did:

- kinetic energy by the simulator's own model (`Backend.audit_kinematics`: MuJoCo's CRBA at
  each logged state);
- the controller potential from the logged pose by a DS evaluator built anew from the task,
  λ_1 V_C(x) (λ_1 as logged: a schedule moves it), the posture, orientation and wall springs
  from the task's targets, and the joint-limit zones from the simulator's own joint ranges;
- the tank re-integrated over each period from the logged gates (eq. 7, in discrete time):
  s ← clip(s + α (−F_D·Δx) − β_s λ_1 f_R(x)·Δx − G, 0, s̄), with Δx = J Δq by the simulator's
  Jacobian, the logged damping force F_D, f_R from the new evaluator (plus a contact task's
  force term as logged, which rides on f_R: `ds_contact`), and G what the recomputed
  springs and the gravity compensation (the simulator's g(q) and gravity potential), held over
  the period, did beyond their potential's loss, the positive work of held damping torques (as
  logged), the share of the posture spring's nullspace projection the tank pays (logged as
  applied, with its share), and the work of what the torque limits changed beyond scaling the
  command (the logged scale σ: every flow is σ times the commanded one);
- the supplied energy from the simulator's Jacobian (`supplied`, as logged by the run);
- the energy the joint friction dissipated, from the simulator's own friction forces as logged
  (`tau_friction`, the backend's), not the ledger's.

It gives three figures:

- `residual_independent`, T + P + s − W(0) − S + F, whose rise over any interval must stay
  within the tolerance, as the ledger's (F: the friction's dissipation, added back as the
  ledger does, docs/energy-audit.md);
- `port_bound`, T + P − W(0) − S + F, which needs no tank at all: as s ≥ 0, it may not rise
  above 0;
- `simulator_energy_error`, Δ(T + V_g) − Σ (τ + τ_e + τ̄_f)ᵀΔq − C by the simulator's own
  energies, the applied torques, the metered friction and the contacts' metered work C: what
  the integrator (and any unmetered force, such as a joint-limit constraint, and what the
  contacts' trapezoid misses) adds, shown apart so that a reader sees where each joule goes.

It also checks that the metered friction did no positive work beyond the tolerance.

With both the ledger's identity and this audit, `closure_gap` = residual − (simulator error −
dissipated + generated + deficit) is 0 to round-off for every run (tested).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from pds.protocol.task import BaselineImpedanceSpec, PassiveDSControllerSpec, TaskSpec
from pds.server.control.ds_contact import activation
from pds.server.control.energy_audit import Verdict
from pds.server.control.factory import build_task_ds
from pds.server.control.rotations import quaternion_wxyz_to_matrix
from pds.sim_backend.backend import AuditKinematics

FloatArray = np.ndarray[Any, np.dtype[np.float64]]


INDEPENDENT_COLUMNS = (
    (
        "simulator_energy_error",
        "simulator's energy error: its T + V_g change minus the work of the applied torques, "
        "the external force, the metered contacts and the metered joint friction",
    ),
    (
        "potential_independent",
        "controller potential recomputed from the pose by a DS evaluator built anew",
    ),
    ("tank_independent", "tank re-integrated from the logged gates (eq. 7)"),
    (
        "residual_independent",
        "T + P + s - W(0) - supplied + friction with the simulator's T, the recomputed P and s "
        "and the friction's dissipation from tau_friction",
    ),
    ("port_bound", "T + P - W(0) - supplied + friction: the tank-free bound, at most 0"),
    (
        "closure_gap",
        "residual - (simulator error - dissipated + generated + deficit): 0 for a sound ledger",
    ),
)
"""(name, description) of the columns this audit adds to a run log, all scalars [J]."""


class Segment(NamedTuple):
    """A stretch of a run under one task: from tick `start` on, `task`'s controller ran;
    `carries` says whether it carried the previous one's motion (spring targets, damping basis,
    schedule clock)."""

    start: int
    task: TaskSpec
    carries: bool
    previous_lambda_1: float = math.nan
    """λ_1 of the controller this one took over from, at the switch's tick (the log's row of
    that tick holds the new controller's); NaN for a baseline, or the first segment."""


def _drawup(values: FloatArray) -> float:
    """max over t0 ≤ t1 of values[t1] − values[t0]."""
    return float(np.max(values - np.minimum.accumulate(values))) if values.size else 0.0


def _log3(rotation: FloatArray) -> FloatArray:
    """The rotation vector of a rotation matrix (its axis times its angle) [rad]."""
    cosine = min(max((float(np.trace(rotation)) - 1.0) / 2.0, -1.0), 1.0)
    angle = math.acos(cosine)
    skew = np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    if angle < 1e-6:
        return 0.5 * skew
    if math.pi - angle > 1e-6:
        return (angle / (2.0 * math.sin(angle))) * skew
    # Near π the skew part vanishes: the axis is the eigenvector of eigenvalue 1.
    values, vectors = np.linalg.eigh(0.5 * (rotation + rotation.T))
    return angle * vectors[:, int(np.argmax(values))]


class _Conservative(NamedTuple):
    """The controller's springs recomputed from the logged motion, per tick."""

    potential: FloatArray
    """Their total potential [J]."""
    force: FloatArray
    """Their end-effector force, world [N], (ticks, 3)."""
    moment: FloatArray
    """Their end-effector moment, world [N m], (ticks, 3)."""
    joint_torque: FloatArray
    """Their joint torque (the posture spring) [N m], (ticks, n)."""
    f_r: FloatArray
    """f_R of the DS at each position [m/s], (ticks, 3)."""


class _Targets(NamedTuple):
    """The orientation and posture springs' targets of a segment (None: the spring is off)."""

    rotation: FloatArray | None
    posture: FloatArray | None


def _segment_targets(
    task: TaskSpec, data: dict[str, FloatArray], start: int, carried: _Targets | None
) -> _Targets:
    """A segment's spring targets: the task's own, else the previous segment's where the
    segment carries its motion with the same spring, else the pose at the segment's start (as
    a controller takes them at its first tick)."""
    orientation, posture = task.orientation, task.posture
    rotation: FloatArray | None = None
    if orientation.stiffness_Nm_per_rad > 0.0:
        if orientation.target_quaternion_wxyz is not None:
            rotation = quaternion_wxyz_to_matrix(orientation.target_quaternion_wxyz)
        elif carried is not None and carried.rotation is not None:
            rotation = carried.rotation
        else:
            rotation = quaternion_wxyz_to_matrix(list(data["ee_quaternion_wxyz"][start]))
    target_q: FloatArray | None = None
    if posture.stiffness_Nm_per_rad > 0.0:
        if posture.target_q_rad is not None:
            target_q = np.asarray(posture.target_q_rad, dtype=float)
        elif carried is not None and carried.posture is not None:
            target_q = carried.posture
        else:
            target_q = data["q"][start].copy()
    return _Targets(rotation, target_q)


def _springs(
    task: TaskSpec, data: dict[str, FloatArray], joint_ranges: FloatArray, targets: _Targets
) -> _Conservative:
    """The DS potential λ_1 V_C (or the baseline's spring) and the posture, orientation, wall
    and joint-limit-zone springs, from the task and the logged motion (`data`: one segment's
    rows), by a DS evaluator built anew (the zones from the simulator's own joint ranges)."""
    ds = build_task_ds(task)
    positions, q = data["ee_position"], data["q"]
    values = [ds.evaluate(x) for x in positions]
    f_r = np.array([v.f_r for v in values])
    controller = task.controller
    if isinstance(controller, PassiveDSControllerSpec):
        lambda_1 = data["lambda_1"]
        potential = lambda_1 * np.array([v.potential for v in values])
        force = lambda_1[:, None] * np.array([v.f_c for v in values])
    elif isinstance(controller, BaselineImpedanceSpec):
        offset = positions - data["reference_position"]
        held = offset
        contact = task.contact
        if contact is not None:
            # In contact the spring's normal part fades as the force comes in (hybrid control).
            normal = np.asarray(contact.surface.unit_normal)
            distance = (positions - np.asarray(contact.surface.point_m)) @ normal
            gamma = np.array([activation(d, contact.activation_distance_m) for d in distance])
            held = offset - (gamma * (offset @ normal))[:, None] * normal
        potential = 0.5 * controller.stiffness_N_per_m * np.sum(offset * held, axis=1)
        force = -controller.stiffness_N_per_m * held
    else:  # pragma: no cover - the factory knows no other controller
        raise TypeError(f"unknown controller {type(controller).__name__}")
    moment = np.zeros_like(force)
    joint_torque = np.zeros_like(q)
    posture = task.posture
    if targets.posture is not None:
        error = q - targets.posture
        potential = potential + 0.5 * posture.stiffness_Nm_per_rad * np.sum(error**2, axis=1)
        joint_torque = -posture.stiffness_Nm_per_rad * error
    orientation = task.orientation
    if targets.rotation is not None:
        target = targets.rotation
        rotations = [quaternion_wxyz_to_matrix(list(w)) for w in data["ee_quaternion_wxyz"]]
        errors = np.array([_log3(target.T @ r) for r in rotations])
        k_r = orientation.stiffness_Nm_per_rad
        potential = potential + 0.5 * k_r * np.sum(errors**2, axis=1)
        moment = -k_r * np.einsum("kij,kj->ki", np.array(rotations), errors)
    workspace = task.limits.workspace
    if workspace is not None and workspace.stiffness_N_per_m > 0.0:
        outside = positions - np.clip(positions, workspace.min_m, workspace.max_m)
        potential = potential + 0.5 * workspace.stiffness_N_per_m * np.sum(outside**2, axis=1)
        force = force - workspace.stiffness_N_per_m * outside
    zone = task.limits.joint_limit_zone
    if zone.stiffness_Nm_per_rad > 0.0:
        low, high = joint_ranges[:, 0], joint_ranges[:, 1]
        middle = 0.5 * (low + high)
        inside = q - np.clip(
            q, np.minimum(low + zone.width_rad, middle), np.maximum(high - zone.width_rad, middle)
        )
        potential = potential + 0.5 * zone.stiffness_Nm_per_rad * np.sum(inside**2, axis=1)
        joint_torque = joint_torque - zone.stiffness_Nm_per_rad * inside
    return _Conservative(potential, force, moment, joint_torque, f_r)


def _tank_params(task: TaskSpec) -> tuple[float, float] | None:
    """(s̄, δ) of a task's tank [J], None for a controller without one."""
    controller = task.controller
    if not isinstance(controller, PassiveDSControllerSpec) or controller.bypass_tank:
        return None
    return controller.tank.capacity_J, controller.tank.band_J


def _tank_changes(
    data: dict[str, FloatArray],
    springs: _Conservative,
    kinematics: AuditKinematics,
) -> FloatArray:
    """What each period of a segment adds to the tank before the clamp [J], from the logged
    gates, with the work of each flow over the period's displacement by the simulator's
    Jacobian (`data`, `springs` and `kinematics`: the segment's rows)."""
    step = np.diff(data["q"], axis=0)
    twist = np.einsum("kij,kj->ki", kinematics.jacobians[:-1], step)  # J Δq
    linear, angular = twist[:, :3], twist[:, 3:]
    scale = data["saturation_scale"][:-1]
    damping_work = np.sum(data["damping_force"][:-1] * linear, axis=1)
    other_damping_work = np.sum(data["dissipative_torque"][:-1] * step, axis=1)
    stored = data["alpha"][:-1] * np.maximum(-damping_work, 0.0)
    # f_R's work as applied (β_R) and the tank's share of it (β_s): what went into the robot is
    # paid in full; of what came out, the tank keeps its share (never more than all of it).
    beta_r, beta_s = data["beta_r"][:-1], data["beta_s"][:-1]
    applied = beta_r * scale * data["lambda_1"][:-1] * np.sum(springs.f_r[:-1] * linear, axis=1)
    # A contact task's force term rides on f_R (F_n = λ_1 f_n, f_n in f_R): its work too.
    force_term = np.nan_to_num(data["contact_force_term"][:-1])
    applied += beta_r * scale * np.sum(force_term * linear, axis=1)
    ratio = np.minimum(np.divide(beta_s, beta_r, out=np.ones_like(beta_s), where=beta_r > 0), 1)
    paid = np.where(applied > 0.0, applied, ratio * applied)
    posture_work = np.sum(data["posture_routed_torque"][:-1] * step, axis=1)
    posture_kept = np.minimum(data["posture_share"][:-1], 1.0) * posture_work
    paid += np.where(posture_work > 0.0, posture_work, posture_kept)
    # A damping torque held over a period may do positive work: generated, paid from the tank.
    paid += np.maximum(damping_work, 0.0) + np.maximum(other_damping_work, 0.0)
    # A spring held over a period does a little more work than its potential loses; so does
    # the gravity compensation g(q) against the simulator's gravity potential.
    gravity = kinematics.gravity_torques[:-1]
    generated = (
        scale
        * (
            np.sum(springs.force[:-1] * linear, axis=1)
            + np.sum(springs.moment[:-1] * angular, axis=1)
            + np.sum(springs.joint_torque[:-1] * step, axis=1)
        )
        + np.sum(gravity * step, axis=1)
        + np.diff(springs.potential)
        - np.diff(data["sim_potential"])
    )
    # What the torque limits changed beyond the uniform scaling (the rare per-joint fallback).
    scaled = gravity + scale[:, None] * (data["tau_command"][:-1] - gravity)
    clipping = np.sum((data["tau"][:-1] - scaled) * step, axis=1)
    return np.asarray(stored - paid - generated - clipping)


def _pay_switch(
    level_J: float, cost_J: float, params: tuple[float, float] | None, contact: bool = False
) -> float:
    """The tank after a switch costing `cost_J` [J] (negative: a refund, which stops at
    s̄ − δ), into a tank of `params` (None: a tankless controller keeps nothing); a contact
    task's tank keeps at most s̄ − δ (`TaskSpaceController._switch_ceiling_J`)."""
    if params is None:
        return 0.0
    capacity, band = params
    level = level_J - cost_J
    if cost_J < 0.0:
        level = min(level, max(min(level_J, capacity), capacity - band))
    ceiling = capacity - band if contact else capacity
    return min(max(level, 0.0), ceiling)


class _Recomputed(NamedTuple):
    """The potential and tank of a whole run, recomputed segment by segment."""

    potential: FloatArray
    tank: FloatArray


def _recompute(
    segments: Sequence[Segment], data: dict[str, FloatArray], kinematics: AuditKinematics
) -> _Recomputed:
    """Each segment's springs from its task (its targets carried or taken at its start), its
    tank re-integrated period by period; at a switch the tank pays P_new − P_old, both
    recomputed at the switch's state."""
    ticks = data["time"].size
    potential = np.empty(ticks)
    tank = np.zeros(ticks)
    ends = [segment.start for segment in segments[1:]] + [ticks - 1]
    targets: _Targets | None = None
    level = 0.0
    previous_potential_at_start = 0.0
    for index, (segment, end) in enumerate(zip(segments, ends, strict=True)):
        start = segment.start
        # The segment's rows, with the next segment's first tick: its last period ends there.
        rows = slice(start, end + 1)
        piece = {name: values[rows] for name, values in data.items()}
        if index + 1 < len(segments):
            # The next segment's first row: this segment's last potential, with its own λ_1.
            piece["lambda_1"] = piece["lambda_1"].copy()
            piece["lambda_1"][-1] = segments[index + 1].previous_lambda_1
        piece_kinematics = AuditKinematics(
            kinematics.jacobians[rows],
            kinematics.gravity_torques[rows],
            kinematics.joint_ranges,
            kinematics.kinetic_J[rows],
            kinematics.gravity_potential_J[rows],
        )
        targets = _segment_targets(segment.task, data, start, targets if segment.carries else None)
        springs = _springs(segment.task, piece, kinematics.joint_ranges, targets)
        params = _tank_params(segment.task)
        if index == 0:
            controller = segment.task.controller
            level = (
                controller.tank.initial_J
                if params is not None and isinstance(controller, PassiveDSControllerSpec)
                else 0.0
            )
        else:
            level = _pay_switch(
                level,
                springs.potential[0] - previous_potential_at_start,
                params,
                segment.task.contact is not None,
            )
        potential[start : end + 1] = springs.potential
        tank[start] = level
        if params is not None:
            capacity = params[0]
            changes = _tank_changes(piece, springs, piece_kinematics).tolist()
            for k, change in enumerate(changes):
                level = min(max(level + change, 0.0), capacity)
                tank[start + k + 1] = level
        else:
            level = 0.0
            tank[start : end + 1] = 0.0
        # Where the next segment starts: this segment's own potential there, before the switch.
        previous_potential_at_start = float(springs.potential[-1])
    return _Recomputed(potential, tank)


def audit_independently(
    segments: Sequence[Segment],
    data: dict[str, FloatArray],
    tolerance_J: float,
    kinematics: AuditKinematics | None,
) -> tuple[dict[str, FloatArray], dict[str, Any], Verdict]:
    """The independent audit of a run log: its columns, its summary figures and its verdict.

    `kinematics` is the simulator's own at each logged q (`Backend.audit_kinematics`). Needs it
    and the simulator's energies (`sim_kinetic`, `sim_potential`): a run without (a backend that
    cannot tell) gets NaN columns and no verdict of its own."""
    ticks = data["time"].size
    if ticks == 0 or kinematics is None or not np.isfinite(data["sim_kinetic"]).all():
        nan = np.full(ticks, np.nan)
        columns = {name: nan.copy() for name, _ in INDEPENDENT_COLUMNS}
        return columns, {"independent_audit": False}, Verdict(True, ())
    kinetic, gravity = data["sim_kinetic"], data["sim_potential"]
    displacement = np.diff(data["q"], axis=0)
    applied = data["tau"][:-1] + data["tau_ext"][:-1]
    torque_work = np.sum(applied * displacement, axis=1) + np.diff(data["contact_supplied"])
    friction_work = np.sum(data["tau_friction"][:-1] * displacement, axis=1)
    friction = np.concatenate(([0.0], -np.cumsum(friction_work)))
    mechanical = kinetic + gravity
    simulator_error = (
        mechanical - mechanical[0] - np.concatenate(([0.0], np.cumsum(torque_work + friction_work)))
    )
    potential, tank = _recompute(segments, data, kinematics)
    supplied = data["supplied"]
    initial = kinetic[0] + potential[0] + data["tank"][0]
    residual = kinetic + potential + tank - initial - supplied + friction
    port_bound = kinetic + potential - initial - supplied + friction
    closure_gap = data["residual"] - (
        simulator_error - data["dissipated"] + data["generated"] + data["tank_deficit"]
    )
    columns = {
        "simulator_energy_error": simulator_error,
        "potential_independent": potential,
        "tank_independent": tank,
        "residual_independent": residual,
        "port_bound": port_bound,
        "closure_gap": closure_gap,
    }
    drawup = _drawup(residual)
    bound = float(np.max(port_bound))
    reasons = []
    if drawup > tolerance_J:
        reasons.append(
            f"the independent residual rose {drawup:.3g} J over an interval (tolerance "
            f"{tolerance_J:.3g} J)"
        )
    if bound > tolerance_J:
        reasons.append(
            f"kinetic plus potential energy exceeded W(0) plus the energy supplied by "
            f"{bound:.3g} J (tolerance {tolerance_J:.3g} J): more than any tank could hold"
        )
    friction_positive = float(np.sum(np.maximum(friction_work, 0.0)))
    if friction_positive > tolerance_J:
        reasons.append(
            f"the simulator's friction forces did {friction_positive:.3g} J of positive work "
            f"by the log (tolerance {tolerance_J:.3g} J)"
        )
    tank_difference = float(np.max(np.abs(tank - data["tank"])))
    if tank_difference > tolerance_J:
        reasons.append(
            f"the controller's tank differs from the one re-integrated from its gates by "
            f"{tank_difference:.3g} J (tolerance {tolerance_J:.3g} J): its books are wrong"
        )
    summary = {
        "independent_audit": True,
        "max_independent_drawup_J": drawup,
        "max_port_bound_J": bound,
        "max_simulator_energy_error_J": float(np.max(np.abs(simulator_error))),
        "max_closure_gap_J": float(np.max(np.abs(closure_gap))),
        "max_tank_difference_J": tank_difference,
        "independent_friction_dissipated_J": float(friction[-1]),
    }
    return columns, summary, Verdict(not reasons, tuple(reasons))
