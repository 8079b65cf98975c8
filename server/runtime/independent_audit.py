"""A second energy audit of a run that takes no number from the controller's bookkeeping after
t = 0, computed from the run log once the run is over.

The ledger's audit (`energy_audit`) uses the controller's own potential and tank: for a tanked
controller its residual is an identity of the ledger (`closure_gap` below is that identity). This
one recomputes each term from what the robot did:

- kinetic energy by the simulator's own model (`Backend.mechanical_energy`: MuJoCo's CRBA);
- the controller potential from the logged pose by a DS evaluator built anew from the task,
  λ_1 V_C(x) (λ_1 as logged: a schedule moves it), and the posture, orientation and wall springs
  from the task's targets;
- the tank re-integrated over each period from the logged gates (eq. 7, in discrete time):
  s ← clip(s + α (−F_D·Δx) − β_s λ_1 f_R(x)·Δx − G, 0, s̄), with Δx = J Δq by the simulator's
  Jacobian, the logged damping force F_D, f_R from the new evaluator, and G what the recomputed
  springs and the gravity compensation (the simulator's g(q) and gravity potential), held over
  the period, did beyond their potential's loss, the positive work of held damping torques (as
  logged), the share of the posture spring's nullspace projection the tank pays (logged as
  applied, with its share), and the work of what the torque limits changed beyond scaling the
  command (the logged scale σ: every flow is σ times the commanded one);
- the supplied energy from the simulator's Jacobian (`supplied`, as logged by the run).

It gives three figures:

- `residual_independent`, T + P + s − W(0) − S, whose rise over any interval must stay within the
  tolerance, as the ledger's;
- `port_bound`, T + P − W(0) − S, which needs no tank at all: as s ≥ 0, it may not rise above 0;
- `simulator_energy_error`, Δ(T + V_g) − Σ (τ + τ_e)ᵀΔq by the simulator's own energies and the
  applied torques: what the integrator (and any unmetered force, such as a joint-limit
  constraint) adds, shown apart so that a reader sees where each joule goes.

With both the ledger's identity and this audit, `closure_gap` = residual − (simulator error −
dissipated + generated + deficit) is 0 to round-off for every run (tested).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from pds.protocol.task import BaselineImpedanceSpec, PassiveDSControllerSpec, TaskSpec
from pds.server.control.factory import build_task_ds
from pds.server.control.task_space import quaternion_wxyz_to_matrix
from pds.server.runtime.energy_audit import Verdict
from pds.sim_backend.backend import AuditKinematics

FloatArray = np.ndarray[Any, np.dtype[np.float64]]


INDEPENDENT_COLUMNS = (
    (
        "simulator_energy_error",
        "simulator's energy error: its T + V_g change minus the work of the applied torques "
        "and the external force",
    ),
    (
        "potential_independent",
        "controller potential recomputed from the pose by a DS evaluator built anew",
    ),
    ("tank_independent", "tank re-integrated from the logged gates (eq. 7)"),
    (
        "residual_independent",
        "T + P + s - W(0) - supplied with the simulator's T and the recomputed P and s",
    ),
    ("port_bound", "T + P - W(0) - supplied: the tank-free bound, at most 0"),
    (
        "closure_gap",
        "residual - (simulator error - dissipated + generated + deficit): 0 for a sound ledger",
    ),
)
"""(name, description) of the columns this audit adds to a run log, all scalars [J]."""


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


def _springs(task: TaskSpec, data: dict[str, FloatArray]) -> _Conservative:
    """The DS potential λ_1 V_C (or the baseline's spring) and the posture, orientation and
    wall springs, from the task and the logged motion, by a DS evaluator built anew."""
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
        potential = 0.5 * controller.stiffness_N_per_m * np.sum(offset**2, axis=1)
        force = -controller.stiffness_N_per_m * offset
    else:  # pragma: no cover - the factory knows no other controller
        raise TypeError(f"unknown controller {type(controller).__name__}")
    moment = np.zeros_like(force)
    joint_torque = np.zeros_like(q)
    posture = task.posture
    if posture.stiffness_Nm_per_rad > 0.0:
        error = q - np.asarray(posture.target_q_rad or q[0])
        potential = potential + 0.5 * posture.stiffness_Nm_per_rad * np.sum(error**2, axis=1)
        joint_torque = -posture.stiffness_Nm_per_rad * error
    orientation = task.orientation
    if orientation.stiffness_Nm_per_rad > 0.0:
        rotations = [quaternion_wxyz_to_matrix(list(w)) for w in data["ee_quaternion_wxyz"]]
        target = (
            quaternion_wxyz_to_matrix(orientation.target_quaternion_wxyz)
            if orientation.target_quaternion_wxyz is not None
            else rotations[0]
        )
        errors = np.array([_log3(target.T @ r) for r in rotations])
        k_r = orientation.stiffness_Nm_per_rad
        potential = potential + 0.5 * k_r * np.sum(errors**2, axis=1)
        moment = -k_r * np.einsum("kij,kj->ki", np.array(rotations), errors)
    workspace = task.limits.workspace
    if workspace is not None and workspace.stiffness_N_per_m > 0.0:
        outside = positions - np.clip(positions, workspace.min_m, workspace.max_m)
        potential = potential + 0.5 * workspace.stiffness_N_per_m * np.sum(outside**2, axis=1)
        force = force - workspace.stiffness_N_per_m * outside
    return _Conservative(potential, force, moment, joint_torque, f_r)


def _tank(
    task: TaskSpec,
    data: dict[str, FloatArray],
    springs: _Conservative,
    kinematics: AuditKinematics,
) -> FloatArray:
    """The tank re-integrated over each period from the logged gates, with the work of each
    flow over the period's displacement by the simulator's Jacobian (0 without a tank)."""
    controller = task.controller
    ticks = data["time"].size
    if not isinstance(controller, PassiveDSControllerSpec) or controller.bypass_tank:
        return np.zeros(ticks)
    capacity = controller.tank.capacity_J
    step = np.diff(data["q"], axis=0)
    twist = np.einsum("kij,kj->ki", kinematics.jacobians[:-1], step)  # J Δq
    linear, angular = twist[:, :3], twist[:, 3:]
    scale = data["saturation_scale"][:-1]
    damping_work = np.sum(data["damping_force"][:-1] * linear, axis=1)
    other_damping_work = np.sum(data["dissipative_torque"][:-1] * step, axis=1)
    stored = data["alpha"][:-1] * np.maximum(-damping_work, 0.0)
    paid = (
        scale
        * data["beta_s"][:-1]
        * data["lambda_1"][:-1]
        * np.sum(springs.f_r[:-1] * linear, axis=1)
    )
    paid += data["posture_share"][:-1] * np.sum(data["posture_routed_torque"][:-1] * step, axis=1)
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
    level = np.empty(ticks)
    level[0] = controller.tank.initial_J
    for k, change in enumerate((stored - paid - generated - clipping).tolist()):
        level[k + 1] = min(max(level[k] + change, 0.0), capacity)
    return level


def audit_independently(
    task: TaskSpec,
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
    torque_work = np.sum((data["tau"][:-1] + data["tau_ext"][:-1]) * displacement, axis=1)
    mechanical = kinetic + gravity
    simulator_error = mechanical - mechanical[0] - np.concatenate(([0.0], np.cumsum(torque_work)))
    springs = _springs(task, data)
    potential = springs.potential
    tank = _tank(task, data, springs, kinematics)
    supplied = data["supplied"]
    initial = kinetic[0] + potential[0] + data["tank"][0]
    residual = kinetic + potential + tank - initial - supplied
    port_bound = kinetic + potential - initial - supplied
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
    summary = {
        "independent_audit": True,
        "max_independent_drawup_J": drawup,
        "max_port_bound_J": bound,
        "max_simulator_energy_error_J": float(np.max(np.abs(simulator_error))),
        "max_closure_gap_J": float(np.max(np.abs(closure_gap))),
        "max_tank_difference_J": float(np.max(np.abs(tank - data["tank"]))),
    }
    return columns, summary, Verdict(not reasons, tuple(reasons))
