"""`pds experiment contact`: the runs of `contact_setup`, their figures of merit, `results.json`,
the figures and the README.

The runs: A, A+I and B at each of `FORCES_N`, each on a table that stays, is removed at
`contact_setup.EVENT_S`, or is lowered by 2 cm then; and two more with the table removed at
20 N: A with its tank nearly spent, and the negative control, A's law without its tank.

Figures of merit per run (`figures`), with the measured normal force F_n the simulator's
contact force along the surface's normal, as the controller reads it:

- **contact**: the first tick with F_n above `CONTACT_THRESHOLD_N`, and the **impact peak**,
  the largest F_n within `IMPACT_WINDOW_S` of it;
- **while moving** (from `SETTLE_S` after contact to the event, or the run's end): the mean of
  F_n, and the RMS of its error against F_d, raw and through a `SENSOR_FILTER_S` moving average
  (a force sensor's low-pass: MuJoCo's soft contact makes a tool sliding with friction lose
  and regain contact every few steps, so the raw force alternates between 0 and about twice
  its mean); the commanded normal force's mean; the path's error along the surface (the
  distance of the tool's projection from the circle), its mean and largest, and the speed;
- **after the event**: how far the tool went beyond the old surface and how fast, the work the
  force term did after it, the tank at the event and at its lowest after it, and the force
  term's share left at the end (β_R for A: 1 full, 0 faded);
- **the audit**: the run's verdict, its largest residual rise and tolerance.
"""

from __future__ import annotations

import concurrent.futures
import datetime
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pds.server.control.robot_model import FloatArray, RobotModel
from pds.server.experiments import contact_setup as setup

COMMAND = "pds experiment contact --out docs/experiments/contact"
FORCES_N = (5.0, 10.0, 20.0)
SECONDS_PER_RUN = 12.0
CONTACT_THRESHOLD_N = 0.5
IMPACT_WINDOW_S = 0.3
SETTLE_S = 1.0
SENSOR_FILTER_S = 0.02
TRACE_EVERY = 10
"""The figures' traces keep every 10th tick (10 ms)."""
WORKERS = 2


@dataclass(frozen=True)
class Case:
    """One run: a controller variant, the force to press with, what happens to the table."""

    variant: setup.Variant
    force_N: float
    event: setup.SurfaceEvent

    @property
    def key(self) -> str:
        return f"{self.variant.name} | {self.force_N:g} N | {self.event.kind}"


def cases(forces: tuple[float, ...] = FORCES_N) -> list[Case]:
    """Every run of the experiment, in the order the results list them."""
    runs = [
        Case(variant, force, setup.SurfaceEvent(kind))
        for kind in ("none", "removed", "lowered")
        for force in forces
        for variant in (setup.A, setup.A_INTEGRAL, setup.B)
    ]
    strongest = max(forces)
    removed = setup.SurfaceEvent("removed")
    runs.append(Case(setup.A_SPENT, strongest, removed))
    runs.append(Case(setup.A_UNTANKED, strongest, removed))
    return runs


def _moving_average(values: FloatArray, ticks: int) -> FloatArray:
    kernel = np.ones(ticks) / ticks
    return np.convolve(values, kernel, mode="same")


def figures(run: setup.ContactRun, period_s: float) -> dict[str, Any]:
    """The run's figures of merit (see the module's docstring)."""
    data, summary = run.result.log.data, run.result.summary
    force = np.nan_to_num(data["normal_force"])
    filtered = _moving_average(force, round(SENSOR_FILTER_S / period_s))
    position, velocity = data["ee_position"], data["ee_velocity"]
    ticks = force.size
    height = position[:, 2] - setup.SURFACE_Z_M
    touching = np.flatnonzero(force > CONTACT_THRESHOLD_N)
    record: dict[str, Any] = {
        "controller": run.variant.name,
        "force_N": run.force_N,
        "event": run.event.kind,
        "passive": bool(summary["passive"]),
        "max_residual_rise_J": summary["max_residual_drawup_J"],
        "tolerance_J": summary["passivity_tolerance_J"],
        "verdict_reasons": summary["verdict_reasons"],
        "tank_min_J": summary["tank_min_J"] if summary["tank_capacity_J"] else None,
    }
    if touching.size == 0:
        record["contact_s"] = None
        return record
    first = int(touching[0])
    impact_end = min(ticks, first + round(IMPACT_WINDOW_S / period_s))
    event_tick = ticks if run.event.kind == "none" else round(run.event.at_s / period_s)
    window = slice(first + round(SETTLE_S / period_s), event_tick)
    cx, cy, _ = setup.CIRCLE_CENTER_M
    radial = np.hypot(position[window, 0] - cx, position[window, 1] - cy) - setup.CIRCLE_RADIUS_M
    planar_speed = np.hypot(velocity[window, 0], velocity[window, 1])
    record.update(
        {
            "contact_s": first * period_s,
            "impact_peak_N": float(force[first:impact_end].max()),
            "moving": {
                "from_s": window.start * period_s,
                "to_s": window.stop * period_s,
                "normal_force_mean_N": float(force[window].mean()),
                "normal_force_rms_error_N": float(
                    np.sqrt(np.mean((filtered[window] - run.force_N) ** 2))
                ),
                "normal_force_rms_error_raw_N": float(
                    np.sqrt(np.mean((force[window] - run.force_N) ** 2))
                ),
                "commanded_normal_force_mean_N": float(-data["command_force"][window, 2].mean()),
                "path_error_mean_mm": float(np.abs(radial).mean() * 1e3),
                "path_error_max_mm": float(np.abs(radial).max() * 1e3),
                "height_error_max_mm": float(np.abs(height[window]).max() * 1e3),
                "speed_mean_m_per_s": float(planar_speed.mean()),
            },
        }
    )
    if run.event.kind != "none":
        record["after_event"] = _after_event(run, event_tick, period_s)
    return record


def _after_event(run: setup.ContactRun, event_tick: int, period_s: float) -> dict[str, Any]:
    """How the run answered the table's removal or lowering (see the module's docstring)."""
    data = run.result.log.data
    after = slice(event_tick, None)
    height = data["ee_position"][after, 2] - setup.SURFACE_Z_M
    velocity = data["ee_velocity"][after]
    gate = np.nan_to_num(data["beta_r"][after], nan=1.0) * data["saturation_scale"][after]
    applied = data["contact_force_term"][after] * gate[:, None]
    step = np.diff(data["ee_position"][event_tick:], axis=0)
    work = float(np.sum(applied[:-1] * step))
    force = np.nan_to_num(data["normal_force"][after])
    tank = data["tank"]
    has_tank = bool(run.result.summary["tank_capacity_J"])
    last_second = slice(-round(1.0 / period_s), None)
    return {
        "depth_max_mm": float(max(0.0, -height.min()) * 1e3),
        "depth_end_mm": float(-height[-1] * 1e3),
        "speed_max_m_per_s": float(np.linalg.norm(velocity, axis=1).max()),
        "force_work_J": work,
        "tank_at_event_J": float(tank[event_tick]) if has_tank else None,
        "tank_min_after_J": float(tank[after].min()) if has_tank else None,
        "force_share_end": float(gate[-1]) if has_tank else None,
        "normal_force_last_second_N": float(force[last_second].mean()),
    }


@dataclass(frozen=True)
class Trace:
    """What the figures draw of one run, every `TRACE_EVERY` ticks."""

    key: str
    time_s: FloatArray
    normal_force_N: FloatArray
    desired_N: FloatArray
    height_mm: FloatArray
    tank_J: FloatArray
    path_xy: FloatArray


def _trace(case: Case, run: setup.ContactRun, period_s: float) -> Trace:
    data = run.result.log.data
    force = _moving_average(np.nan_to_num(data["normal_force"]), round(SENSOR_FILTER_S / period_s))
    every = slice(None, None, TRACE_EVERY)
    return Trace(
        case.key,
        data["time"][every].copy(),
        force[every].copy(),
        data["normal_force_desired"][every].copy(),
        ((data["ee_position"][:, 2] - setup.SURFACE_Z_M) * 1e3)[every].copy(),
        data["tank"][every].copy(),
        data["ee_position"][every, :2].copy(),
    )


def _run_case(case: Case, seconds: float) -> tuple[dict[str, Any], Trace]:
    """One run, in a worker process: its figures and its trace."""
    run = setup.run_one(case.variant, case.force_N, case.event, seconds, RobotModel())
    period = run.result.summary["period_s"]
    return figures(run, period), _trace(case, run, period)


def protocol() -> dict[str, Any]:
    """The setup's figures, as the results record them."""
    return {
        "tool": {"sphere_radius_m": setup.TOOL_RADIUS_M, "on": "the end-effector point"},
        "table": {"top_z_m": setup.TABLE_TOP_Z_M, "friction": setup.FRICTION},
        "surface_z_m": setup.SURFACE_Z_M,
        "motion": {
            "limit_cycle_center_m": list(setup.CIRCLE_CENTER_M),
            "radius_m": setup.CIRCLE_RADIUS_M,
            "speed_m_per_s": setup.CIRCLE_SPEED_M_PER_S,
            "start_above_m": setup.START_HEIGHT_M,
        },
        "A": {
            "lambdas_Ns_per_m": list(setup.LAMBDAS),
            "approach_rate_per_s": setup.APPROACH_RATE_PER_S,
            "normal_stiffness_N_per_m": setup.LAMBDAS[0] * setup.APPROACH_RATE_PER_S,
            "activation_distance_m": setup.ACTIVATION_DISTANCE_M,
            "tank_capacity_J": setup.TANK_CAPACITY_J,
            "tank_initial_J": setup.TANK_INITIAL_J,
            "spent_tank_initial_J": setup.SPENT_TANK_INITIAL_J,
        },
        "A+I": {
            "integral_gain_per_s": setup.INTEGRAL_GAIN_PER_S,
            "integral_limit_ratio": setup.INTEGRAL_LIMIT_RATIO,
        },
        "B": {
            "stiffness_N_per_m": setup.B_STIFFNESS_N_PER_M,
            "damping_Ns_per_m": setup.B_DAMPING_NS_PER_M,
            "normal_direction": "force-controlled in contact: the spring's normal part fades "
            "as the force term comes in",
        },
        "event_s": setup.EVENT_S,
        "lowered_by_m": setup.LOWERED_BY_M,
        "removed_by_m": setup.REMOVED_BY_M,
        "sensor_filter_s": SENSOR_FILTER_S,
        "settle_s": SETTLE_S,
    }


def run_experiment(
    out: Path,
    seconds: float = SECONDS_PER_RUN,
    forces: tuple[float, ...] = FORCES_N,
    progress: Callable[[int, int], None] | None = None,
    command: str = COMMAND,
) -> dict[str, Any]:
    """Every case, then `results.json`, the figures and the README in `out`."""
    from pds.server.experiments import contact_figures, contact_readme

    if seconds <= setup.EVENT_S + SETTLE_S:
        raise ValueError(
            f"seconds: expected more than the event's {setup.EVENT_S:g} s plus "
            f"{SETTLE_S:g} s, got {seconds:g}"
        )
    out.mkdir(parents=True, exist_ok=True)
    todo = cases(forces)
    records: dict[str, dict[str, Any]] = {}
    traces: dict[str, Trace] = {}
    with concurrent.futures.ProcessPoolExecutor(WORKERS) as pool:
        futures = {pool.submit(_run_case, case, seconds): case for case in todo}
        for done, future in enumerate(concurrent.futures.as_completed(futures), start=1):
            case = futures[future]
            records[case.key], traces[case.key] = future.result()
            if progress is not None:
                progress(done, len(todo))
    runs = [records[case.key] for case in todo]
    results: dict[str, Any] = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": command,
        "seconds_per_run": seconds,
        "forces_N": list(forces),
        "protocol": protocol(),
        "runs": runs,
        "findings": findings(runs),
    }
    (out / "results.json").write_text(json.dumps(results, indent=2, allow_nan=False) + "\n")
    contact_figures.draw(traces, forces, out, SENSOR_FILTER_S * 1e3)
    contact_readme.write_readme(results, out / "README.md")
    return results


PROMISED = ("A", "A+I", "A, tank nearly spent")
"""The variants whose every run must pass the audit: the passive DS with its tank."""


def _run(runs: list[dict[str, Any]], controller: str, force: float, event: str) -> dict[str, Any]:
    for run in runs:
        if (run["controller"], run["force_N"], run["event"]) == (controller, force, event):
            return run
    raise KeyError((controller, force, event))


def findings(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """What the runs show, as the summary and the README state it."""
    promised = [run for run in runs if run["controller"] in PROMISED]
    untanked = [run for run in runs if run["controller"] == "A without tank"]
    baseline = [run for run in runs if run["controller"] == "B"]
    forces = sorted({run["force_N"] for run in runs})
    per_force: dict[str, Any] = {}
    for force in forces:
        row: dict[str, Any] = {}
        for controller in ("A", "A+I", "B"):
            steady = _run(runs, controller, force, "none")
            removed = _run(runs, controller, force, "removed")
            lowered = _run(runs, controller, force, "lowered")
            moving = steady.get("moving", {})
            row[controller] = {
                "normal_force_mean_N": moving.get("normal_force_mean_N"),
                "normal_force_rms_error_N": moving.get("normal_force_rms_error_N"),
                "impact_peak_N": steady.get("impact_peak_N"),
                "path_error_mean_mm": moving.get("path_error_mean_mm"),
                "removed_depth_max_mm": removed.get("after_event", {}).get("depth_max_mm"),
                "removed_speed_max_m_per_s": removed.get("after_event", {}).get(
                    "speed_max_m_per_s"
                ),
                "removed_force_work_J": removed.get("after_event", {}).get("force_work_J"),
                "lowered_force_last_second_N": lowered.get("after_event", {}).get(
                    "normal_force_last_second_N"
                ),
            }
        per_force[f"{force:g} N"] = row
    return {
        "passive_where_promised": all(run["passive"] for run in promised),
        "promised_runs_passive": f"{sum(run['passive'] for run in promised)} of {len(promised)}",
        "negative_control_flagged": bool(untanked) and not any(run["passive"] for run in untanked),
        "negative_control_residual_rise_J": [run["max_residual_rise_J"] for run in untanked],
        "baseline_runs_flagged": (
            f"{sum(not run['passive'] for run in baseline)} of {len(baseline)}"
        ),
        "by_force": per_force,
    }


def summary_lines(results: dict[str, Any]) -> list[str]:
    """The findings in plain words, one line each, for the command's output."""
    found = results["findings"]
    lines = [
        f"audit: A, A+I and A with a nearly spent tank passive in {found['promised_runs_passive']} "
        f"runs; A's law without its tank flagged: {found['negative_control_flagged']}; B flagged "
        f"in {found['baseline_runs_flagged']}",
    ]
    for force, row in found["by_force"].items():
        a, b = row["A"], row["B"]
        lines.append(
            f"{force}: force RMS error A {_fmt(a['normal_force_rms_error_N'])} N, B "
            f"{_fmt(b['normal_force_rms_error_N'])} N; impact A {_fmt(a['impact_peak_N'])} N, B "
            f"{_fmt(b['impact_peak_N'])} N; table removed: A went {_fmt(a['removed_depth_max_mm'])}"
            f" mm beyond it, B {_fmt(b['removed_depth_max_mm'])} mm"
        )
    return lines


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3g}"
