"""The plate-insertion experiment's figures of merit, per run: where the plate ended (`outcome`),
how far the path strayed from the nominal DS curve, the contact force at impact and after it,
the plate's yaw and tilt before contact, where the impact came from, and the audits."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pds.server.control.robot_model import FloatArray
from pds.server.control.rotations import quaternion_wxyz_to_matrix
from pds.server.experiments.plate_insertion import (
    BASE_TOP_Z_M,
    RACK_LENGTH_X_M,
    RACK_X_M,
    SLOT_WIDTH_M,
    WALL_HEIGHT_M,
    WALL_THICKNESS_M,
    Location,
    RunRecord,
    impact_direction,
    plate_yaw_deg,
    wall_positions,
)


def path_deviation(path: FloatArray, nominal: FloatArray) -> tuple[float, float]:
    """(mean, max) distance [m] of each path point to the nominal polyline."""
    starts, ends = nominal[:-1], nominal[1:]
    segment = ends - starts
    lengths = np.maximum((segment**2).sum(axis=1), 1e-18)
    distances = np.empty(len(path))
    for i, point in enumerate(path):
        t = np.clip(((point - starts) * segment).sum(axis=1) / lengths, 0.0, 1.0)
        closest = starts + t[:, None] * segment
        distances[i] = np.sqrt(((closest - point) ** 2).sum(axis=1)).min()
    return float(distances.mean()), float(distances.max())


SEATED_WITHIN_M = 0.005
"""A plate is seated when its lowest edge is within this of the rack's base top [m]."""
ON_TOP_WITHIN_M = 0.005
"""… and rests on the rack when its lowest edge is within this of the wall tops, or above."""
TOUCHING_N = 1e-6
OUTCOMES = (
    "seated",
    "caught in the slot",
    "in another slot",
    "on the rack",
    "hovering",
    "under the rack",
    "beside the rack",
)


def outcome(record: RunRecord, location: Location) -> str:
    """Where the plate ended, one of `OUTCOMES` (the paper's "placed correctly" is seated). Over
    the rack means within its length and between its outer walls; touching, a plate–rack
    contact force in the run's last 1/30:

    - *seated*: over the rack, between the target slot's walls, its lowest edge within
      `SEATED_WITHIN_M` of the base's top;
    - *caught in the slot*: between the target slot's walls, touching, its edge between the
      base and the wall tops (held by a wall's face, not down);
    - *in another slot*: over the rack outside the target slot, its edge below the wall tops;
    - *on the rack*: over it, touching, its lowest edge at the wall tops or above (less
      `ON_TOP_WITHIN_M`): resting on them;
    - *hovering*: over it without touching it (in the target slot or above the walls);
    - *under the rack*: outside it, its lowest edge below the base's top (pressed against the
      rack's side);
    - *beside the rack*: anywhere else (it never got there).
    """
    walls = wall_positions(location)
    center = record.plate_center_m
    bottom = record.plate_bottom_z_m
    in_target = abs(center[1] - location.slot_y_m) < SLOT_WIDTH_M / 2
    over_rack = (
        abs(center[0] - RACK_X_M) < RACK_LENGTH_X_M / 2
        and walls[0] - WALL_THICKNESS_M / 2 < center[1] < walls[-1] + WALL_THICKNESS_M / 2
    )
    tail = record.contact_force_N[-max(1, len(record.contact_force_N) // 30) :]
    touching = bool(np.max(tail) > TOUCHING_N)
    below_the_tops = bottom < BASE_TOP_Z_M + WALL_HEIGHT_M - ON_TOP_WITHIN_M
    if not over_rack:
        return "under the rack" if bottom < BASE_TOP_Z_M else "beside the rack"
    if in_target and bottom < BASE_TOP_Z_M + SEATED_WITHIN_M:
        return "seated"
    if not in_target and below_the_tops:
        return "in another slot"
    if not touching:
        return "hovering"
    return "caught in the slot" if below_the_tops else "on the rack"


def tool_tilt_deg(quaternion_wxyz: FloatArray) -> float:
    """The tool axis's angle from straight down [°]: the plate's plane tilted out of the
    vertical, which carries its lowest edge sideways by 0.21 m · sin(tilt)."""
    axis = quaternion_wxyz_to_matrix([float(v) for v in quaternion_wxyz])[:, 2]
    return math.degrees(math.acos(min(1.0, max(-1.0, -float(axis[2])))))


def figures(record: RunRecord, location: Location, period_s: float) -> dict[str, Any]:
    """One run's figures of merit (the README's table says what each is)."""
    data = record.result.log.data
    path = data["ee_position"]
    mean_dev, max_dev = path_deviation(path, record.nominal_m)
    force = record.contact_force_N
    touching = np.flatnonzero(force > TOUCHING_N)
    window = max(1, round(0.05 / period_s))
    if touching.size:
        first = int(touching[0])
        before = max(first - 1, 0)
        impact = float(force[first : first + window].max())
        impact_s = first * period_s
    else:
        first = before = len(force) - 1
        impact, impact_s = 0.0, None
    tail = force[-max(1, round(0.5 / period_s)) :]
    summary = record.result.summary
    return {
        "seed": record.seed,
        "outcome": outcome(record, location),
        "mean_deviation_m": round(mean_dev, 5),
        "max_deviation_m": round(max_dev, 5),
        "impact_time_s": None if impact_s is None else round(impact_s, 3),
        "impact_speed_m_per_s": None
        if impact_s is None
        else round(float(np.linalg.norm(data["ee_velocity"][first])), 4),
        "impact_force_N": round(impact, 3),
        "peak_contact_force_N": round(float(force.max()), 3),
        "final_contact_force_N": round(float(tail.mean()), 3),
        "final_plate_center_m": [round(float(v), 4) for v in record.plate_center_m],
        "final_plate_bottom_z_m": round(record.plate_bottom_z_m, 4),
        "pre_contact_plate_yaw_deg": round(float(record.plate_yaw_deg[before]), 2),
        "pre_contact_tool_tilt_deg": round(tool_tilt_deg(data["ee_quaternion_wxyz"][before]), 2),
        "final_plate_yaw_deg": round(plate_yaw_deg(record.plate_normal), 2),
        "impact_direction": impact_direction(record.impact_normal),
        "impact_normal": None
        if record.impact_normal is None
        else [round(float(v), 3) for v in record.impact_normal],
        "max_passivity_residual_J": summary["max_passivity_residual_J"],
        "max_residual_drawup_J": summary["max_residual_drawup_J"],
        "max_independent_drawup_J": summary.get("max_independent_drawup_J"),
        "max_simulator_energy_error_J": summary.get("max_simulator_energy_error_J"),
        "friction_dissipated_J": summary["friction_dissipated_J"],
        "contact_work_J": summary["contact_work_J"],
        "passivity_tolerance_J": summary["passivity_tolerance_J"],
        "passive": summary["passive"],
        "verdict_reasons": summary["verdict_reasons"],
    }
