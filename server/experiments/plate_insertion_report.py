"""`pds experiment plate-insertion`: the experiment of `plate_insertion`, run the way the paper
describes it, with every choice fixed before the full run (`protocol`), then its figures in the
paper's Fig. 4 layout, `results.json` and a `README.md`.

Per friction setting (`plate_insertion.FRICTION_SETTINGS`):

1. the λ_1 calibration (`lambda1_calibration`): the smallest λ_1 that starts the arm from every
   start; under the paper-ratio friction it is the paper's 20 N·s/m, by construction of the
   friction's scale;
2. B's k by the paper's rule (`plate_b_gains.stiffness_rule`), critically damped;
3. the runs: every location × seeded start × controller, 15 s each;
4. under the paper-ratio friction, also B's damping swept from 20 N·s/m to critical, and both
   controllers with a rotational spring (not the paper's: a diagnosis of A's failures).

The sweeps report what the rules give; the runs use the values fixed in the code
(`PAPER_RATIO_FRICTION_SCALE`, `B_STIFFNESS_N_PER_M`), and the results say whether the two agree.
`sweeps=False` skips the sweeps (the smoke test's quick run).
"""

from __future__ import annotations

import concurrent.futures
import datetime
import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pds.protocol.robots import JointFriction
from pds.server.control.robot_model import FloatArray, RobotModel
from pds.server.experiments import lambda1_calibration as calibration
from pds.server.experiments import plate_b_gains as b_gains
from pds.server.experiments import plate_insertion as setup
from pds.server.experiments import plate_outcomes as outcomes
from pds.sim_backend.mujoco_backend import STICTION_IMPEDANCE

COMMAND = "pds experiment plate-insertion --out docs/experiments/plate-insertion"
SECONDS_PER_RUN = 15.0
"""Each run's length [s]: six times the 2.5 s the learned DS's nominal curve takes to come
within 1 cm of the attractor, so that a controller that lags its DS still has time to arrive."""
WORKERS = 2
MAIN_SETTING = "paper-ratio"
"""The friction setting of the experiment proper; the other is the published figures'."""
ORIENTATION_SPRING_NM_PER_RAD = 5.0
"""The diagnosis's rotational spring toward the start orientation, both controllers [N·m/rad]."""
TRACE_EVERY = 10
"""The figures' paths keep every 10th tick (10 ms)."""


@dataclass(frozen=True)
class Condition:
    """One set of runs: a friction setting, the gains, which controllers, and its name."""

    setting: str
    gains: setup.Gains
    controllers: tuple[str, ...]
    label: str


@dataclass(frozen=True)
class Trace:
    """What a figure draws of one run: the flange's YZ path, the nominal curve's, and the
    plate–rack contact force at every tick."""

    controller: str
    location: str
    path_yz: FloatArray
    nominal_yz: FloatArray
    contact_force_N: FloatArray


def _run_job(
    condition: Condition,
    location: setup.Location,
    controller: str,
    seed: int,
    seconds: float,
    ds: str,
) -> tuple[dict[str, Any], Trace]:
    """One run, in a worker process: its figures and its trace."""
    with tempfile.TemporaryDirectory(prefix="pds-plate-") as folder:
        scene = Path(folder) / "scene.xml"
        scene.write_text(setup.scene_xml(location))
        record = setup.run_one(
            location,
            controller,
            seed,
            seconds,
            RobotModel(),
            scene,
            setup.FRICTION_SETTINGS[condition.setting],
            ds=ds,
            gains=condition.gains,
        )
    path = record.result.log.data["ee_position"]
    trace = Trace(
        controller,
        location.name,
        path[::TRACE_EVERY, 1:].copy(),
        record.nominal_m[:, 1:].copy(),
        record.contact_force_N.copy(),
    )
    return outcomes.figures(record, location, 1e-3), trace


Key = tuple[str, str, str, str]
"""(condition label, friction setting, location, controller)."""


def run_conditions(
    conditions: list[Condition],
    locations: tuple[setup.Location, ...],
    runs: int,
    seconds: float,
    ds: str,
    progress: Callable[[str], None] | None = None,
) -> tuple[dict[Key, list[dict[str, Any]]], dict[Key, list[Trace]]]:
    """Every run of every condition, in `WORKERS` processes: the figures and traces per key,
    in seed order."""
    jobs = [
        (condition, location, controller, seed)
        for condition in conditions
        for location in locations
        for controller in condition.controllers
        for seed in range(runs)
    ]
    figures: dict[Key, list[dict[str, Any]]] = {}
    traces: dict[Key, list[Trace]] = {}
    started = time.monotonic()
    with concurrent.futures.ProcessPoolExecutor(WORKERS) as pool:
        futures = {
            pool.submit(_run_job, condition, location, controller, seed, seconds, ds): (
                condition.label,
                condition.setting,
                location.name,
                controller,
            )
            for condition, location, controller, seed in jobs
        }
        for done, future in enumerate(concurrent.futures.as_completed(futures), 1):
            key = futures[future]
            run_figures, trace = future.result()
            figures.setdefault(key, []).append(run_figures)
            traces.setdefault(key, []).append(trace)
            if progress is not None:
                progress(
                    f"{key[0]}, {key[1]} friction, {key[2]} {key[3]}: {done}/{len(jobs)} runs, "
                    f"{time.monotonic() - started:.0f} s"
                )
    for key, rows in figures.items():
        order = np.argsort([row["seed"] for row in rows])
        figures[key] = [rows[i] for i in order]
        traces[key] = [traces[key][i] for i in order]
    return figures, traces


def aggregate(per_run: list[dict[str, Any]]) -> dict[str, Any]:
    """One location and controller over its runs: outcome counts, means and spreads, audits."""

    def stats(key: str) -> dict[str, float] | None:
        values = np.array([run[key] for run in per_run if run[key] is not None], dtype=float)
        if not values.size:
            return None
        return {
            "mean": round(float(values.mean()), 5),
            "min": round(float(values.min()), 5),
            "max": round(float(values.max()), 5),
        }

    def largest(key: str) -> float | None:
        values = [run[key] for run in per_run if run[key] is not None]
        return max(values) if values else None

    counts = {name: sum(run["outcome"] == name for run in per_run) for name in outcomes.OUTCOMES}
    return {
        "runs": len(per_run),
        "seated": counts["seated"],
        "outcomes": {name: count for name, count in counts.items() if count},
        "mean_deviation_m": stats("mean_deviation_m"),
        "max_deviation_m": stats("max_deviation_m"),
        "impact_speed_m_per_s": stats("impact_speed_m_per_s"),
        "impact_force_N": stats("impact_force_N"),
        "peak_contact_force_N": stats("peak_contact_force_N"),
        "final_contact_force_N": stats("final_contact_force_N"),
        "pre_contact_plate_yaw_deg": stats("pre_contact_plate_yaw_deg"),
        "pre_contact_tool_tilt_deg": stats("pre_contact_tool_tilt_deg"),
        "impact_from": {
            direction: sum(run["impact_direction"] == direction for run in per_run)
            for direction in ("above", "side")
        }
        | {"none": sum(run["impact_direction"] is None for run in per_run)},
        "max_residual_drawup_J": largest("max_residual_drawup_J"),
        "max_independent_drawup_J": largest("max_independent_drawup_J"),
        "max_simulator_energy_error_J": largest("max_simulator_energy_error_J"),
        "passivity_tolerance_J": min(run["passivity_tolerance_J"] for run in per_run),
        "friction_dissipated_J": stats("friction_dissipated_J"),
        "contact_work_J": stats("contact_work_J"),
        "passive_runs": sum(bool(run["passive"]) for run in per_run),
        "per_run": per_run,
    }


FINDINGS = {
    "A_seats_the_plate": "A places the plate correctly: seated, in every run at the location "
    '("controller A consistently placed the plate correctly")',
    "A_keeps_the_shape": "A respects the shape of the motion: a smaller mean deviation from the "
    "nominal curve than B",
    "A_presses_less_after_impact": "A has the lower contact force after impact (the final "
    "force), where both controllers touched the rack in every run",
}


def findings(table: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The paper's three findings location by location, each with the numbers it rests on
    (`reproduced` None: not testable here), and the audits' verdicts."""
    result: dict[str, Any] = {key: {} for key in FINDINGS}
    result["audits"] = {}
    for name, row in table.items():
        a, b = row["A"], row["B"]
        result["A_seats_the_plate"][name] = {
            "reproduced": a["seated"] == a["runs"],
            "A_seated": a["seated"],
            "B_seated": b["seated"],
            "runs": a["runs"],
            "A_outcomes": a["outcomes"],
            "B_outcomes": b["outcomes"],
        }
        a_dev, b_dev = a["mean_deviation_m"]["mean"], b["mean_deviation_m"]["mean"]
        result["A_keeps_the_shape"][name] = {
            "reproduced": a_dev < b_dev,
            "A_mean_deviation_mm": round(1e3 * a_dev, 2),
            "B_mean_deviation_mm": round(1e3 * b_dev, 2),
        }
        both_touched = a["impact_from"]["none"] == 0 and b["impact_from"]["none"] == 0
        a_force, b_force = a["final_contact_force_N"]["mean"], b["final_contact_force_N"]["mean"]
        result["A_presses_less_after_impact"][name] = {
            "reproduced": (a_force < b_force) if both_touched else None,
            "A_final_force_N": round(a_force, 3),
            "B_final_force_N": round(b_force, 3),
            "A_runs_without_contact": a["impact_from"]["none"],
            "B_runs_without_contact": b["impact_from"]["none"],
        }
        result["audits"][name] = {
            "A_passive_runs": a["passive_runs"],
            "B_flagged_runs": b["runs"] - b["passive_runs"],
            "runs": a["runs"],
        }
    return result


def table_of(
    figures: dict[Key, list[dict[str, Any]]],
    label: str,
    setting: str,
    locations: tuple[setup.Location, ...],
    controllers: dict[str, str] | None = None,
) -> dict[str, dict[str, Any]]:
    """The per-location table of a condition; `controllers` maps a controller to the label of
    the condition its runs come from (default: `label`)."""
    sources = controllers or {}
    return {
        location.name: {
            controller: aggregate(
                figures[(sources.get(controller, label), setting, location.name, controller)]
            )
            for controller in setup.CONTROLLERS
        }
        for location in locations
    }


def friction_record(joint_friction: JointFriction) -> dict[str, Any]:
    """The simulated arm's joint friction as the results record it."""
    return {
        "coulomb_Nm": [round(v, 6) for v in joint_friction.coulomb_Nm],
        "viscous_Nms_per_rad": list(joint_friction.viscous_Nms_per_rad),
        "stiction_impedance": STICTION_IMPEDANCE,
        "source": joint_friction.source,
    }


def protocol(inertia_kg: float) -> dict[str, Any]:
    """Every choice the runs rest on, fixed from the paper's description before the full run."""
    from pds.server.experiments import plate_demonstrations as demos

    return {
        "task_ds": {
            "kind": "learned",
            "method": "lmds",
            "demonstrations": "server/experiments/plate_reach_demonstrations/<location>.csv",
            "procedure": {
                "starts_yz_of_half_ranges": [list(start) for start in demos.STARTS_YZ],
                "clearance_m": demos.CLEARANCE_M,
                "mean_speed_m_s": demos.MEAN_SPEED_M_S,
            },
        },
        "start_region": {
            "center_m": list(setup.START_CENTER_M),
            "half_range_m": list(setup.START_HALF_RANGE_M),
        },
        "A": {
            "lambdas_Ns_per_m": [20.0, 200.0, 200.0],
            "tank_J": {"capacity": 10.0, "initial": 10.0},
            "rule": "lambda_1 = 20, the paper's; the friction is scaled so that it is the "
            "smallest that starts the arm from every start (lambda1_calibration)",
        },
        "B": {
            "stiffness_rule": f"the smallest k with which B, in free motion (no rack) from the "
            f"start region's centre, ends within {b_gains.REACHED_WITHIN_M * 1e3:g} mm of the "
            "attractor in the run's time, at every location",
            "damping_rule": "critical on the largest eigenvalue of the translational "
            "task-space inertia over the start poses, 2 sqrt(k m)",
            "largest_task_space_inertia_kg": round(inertia_kg, 4),
        },
        "rotation": {"damping_Nms_per_rad": setup.ROTATION_DAMPING_NMS_PER_RAD, "stiffness": 0.0},
        "friction_settings": {
            "paper-ratio": f"the published figures times {setup.PAPER_RATIO_FRICTION_SCALE:g}",
            "published": "the iiwa14 profile's published figures",
        },
        "lambda_1_calibration": {
            "departed_when_beyond_m": calibration.BALL_M,
            "within_s": calibration.WINDOW_S,
            "starts": ["centre" if s is None else f"seed {s}" for s in calibration.STARTS],
        },
        "outcomes": list(outcomes.OUTCOMES),
        "seated_within_m": outcomes.SEATED_WITHIN_M,
    }


def run_experiment(
    out: Path,
    runs: int = 5,
    seconds: float = SECONDS_PER_RUN,
    locations: tuple[setup.Location, ...] = setup.LOCATIONS,
    settings: tuple[str, ...] = tuple(setup.FRICTION_SETTINGS),
    ds: str = setup.DEFAULT_DS,
    sweeps: bool = True,
    progress: Callable[[str], None] | None = None,
    command: str = COMMAND,
) -> dict[str, Any]:
    """The experiment (see the module), into `out`; returns the results; `command` is what the
    README says regenerates them (the command line that ran)."""
    from pds.server.experiments import plate_insertion_figures as drawing
    from pds.server.experiments import plate_insertion_readme as readme

    out.mkdir(parents=True, exist_ok=True)
    inertia = b_gains.largest_inertia_kg(RobotModel(), calibration.STARTS)
    conditions: list[Condition] = []
    per_setting: dict[str, dict[str, Any]] = {}
    for setting in settings:
        friction = setup.FRICTION_SETTINGS[setting]
        stiffness = b_gains.B_STIFFNESS_N_PER_M[setting]
        damping = round(b_gains.critical_damping(stiffness, inertia), 2)
        gains = setup.Gains(20.0, stiffness, damping)
        record: dict[str, Any] = {
            "joint_friction": friction_record(friction),
            "gains": {
                "A_lambda_1_Ns_per_m": gains.lambda_1_Ns_per_m,
                "B_stiffness_N_per_m": stiffness,
                "B_damping_Ns_per_m": damping,
            },
        }
        conditions.append(Condition(setting, gains, setup.CONTROLLERS, "main"))
        if sweeps:
            if progress is not None:
                progress(f"{setting} friction: the λ_1 calibration")
            found = calibration.calibrate_all(friction, locations, ds)
            starting = calibration.starting_lambda_1(found)
            record["lambda_1_calibration"] = {
                "lambda_1_Ns_per_m": starting,
                "paper_lambda_1_Ns_per_m": calibration.PAPER_LAMBDA_1_NS_PER_M,
                "calibrations": [c.as_dict() for c in found],
            }
            if progress is not None:
                progress(f"{setting} friction: λ_1 = {starting:.4g} N·s/m; B's k sweep")
            swept = b_gains.stiffness_rule(friction, seconds, locations, ds, inertia)
            rule_k = max(s.stiffness_N_per_m for s in swept)
            record["b_stiffness_sweep"] = {
                "stiffness_N_per_m": rule_k,
                "fixed_N_per_m": stiffness,
                "agrees": abs(rule_k - stiffness) <= b_gains.K_RESOLUTION * stiffness,
                "locations": [s.as_dict() for s in swept],
            }
        if sweeps and setting == MAIN_SETTING:
            record["damping_sweep_Ns_per_m"] = b_gains.damping_sweep(damping)
            for value in record["damping_sweep_Ns_per_m"][:-1]:
                swept_gains = setup.Gains(20.0, stiffness, value)
                conditions.append(Condition(setting, swept_gains, ("B",), f"d = {value:g}"))
            spring = setup.Gains(20.0, stiffness, damping, ORIENTATION_SPRING_NM_PER_RAD)
            conditions.append(Condition(setting, spring, setup.CONTROLLERS, "orientation spring"))
        per_setting[setting] = record
    figures, traces = run_conditions(conditions, locations, runs, seconds, ds, progress)

    for setting, record in per_setting.items():
        table = table_of(figures, "main", setting, locations)
        record["locations"] = table
        record["findings"] = findings(table)
        if "damping_sweep_Ns_per_m" in record:
            sweep = []
            for value in record["damping_sweep_Ns_per_m"]:
                label = (
                    "main" if value == record["gains"]["B_damping_Ns_per_m"] else f"d = {value:g}"
                )
                swept_table = table_of(figures, label, setting, locations, {"A": "main"})
                sweep.append(
                    {
                        "damping_Ns_per_m": value,
                        "damping_ratio": round(
                            value
                            / b_gains.critical_damping(
                                record["gains"]["B_stiffness_N_per_m"], inertia
                            ),
                            3,
                        ),
                        "B": {name: row["B"] for name, row in swept_table.items()},
                        "findings": findings(swept_table),
                    }
                )
            record["damping_sweep"] = sweep
            spring_table = table_of(figures, "orientation spring", setting, locations)
            record["orientation_spring"] = {
                "stiffness_Nm_per_rad": ORIENTATION_SPRING_NM_PER_RAD,
                "locations": spring_table,
                "findings": findings(spring_table),
            }
    results = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": command,
        "runs_per_location_and_controller": runs,
        "seconds_per_run": seconds,
        "sweeps": sweeps,
        "protocol": protocol(inertia),
        "settings": per_setting,
    }
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    for setting in per_setting:
        drawing.fig4(
            {key: value for key, value in traces.items() if key[:2] == ("main", setting)},
            locations,
            out / f"fig4-{setting}.png",
            f"{setting} friction",
        )
    readme.write_readme(results, out / "README.md")
    return results
