"""`pds experiment plate-insertion`: run the experiment of `plate_insertion`, then write its
figures (in the spirit of the paper's Fig. 4), `results.json` and a `README.md` with the table.

Per location and controller the table gives: placements (plate in the target slot), the mean
and maximum deviation of the path from the nominal DS curve, the contact force at impact (the
largest in the first 50 ms of contact), its peak, its final value, the plate's yaw just before
first contact and at the end, where the impact came from, and the largest passivity residual
against its tolerance. Means over the runs, with the spread (min–max) where it helps.

Then the sweep of the DS's gain (`setup.GAIN_SWEEP_PER_S`): the same runs at each other gain,
in worker processes, reported as placements, final force, deviation and impact directions.
"""

from __future__ import annotations

import concurrent.futures
import datetime
import json
import os
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from pds.protocol.robots import JointFriction
from pds.server.control.robot_model import RobotModel
from pds.server.experiments import plate_insertion as setup
from pds.sim_backend.mujoco_backend import STICTION_IMPEDANCE

MOVING_AVERAGE_S = 0.1
"""Window of the force's moving average in the force figure [s]."""
COMMAND = "pds experiment plate-insertion --out docs/experiments/plate-insertion"
SECONDS_PER_RUN = 15.0
"""Each run's length [s]: more than twice the 6.6 s the nominal curve takes to come within
1 cm of the attractor, so that a controller that lags its DS still has time to arrive."""
SWEEP_WORKERS = max(1, min(2, os.cpu_count() or 1))


def run_experiment(
    out: Path,
    runs: int = 5,
    seconds: float = SECONDS_PER_RUN,
    locations: tuple[setup.Location, ...] = setup.LOCATIONS,
    progress: Callable[[str], None] | None = None,
    joint_friction: JointFriction | None = setup.JOINT_FRICTION,
    gains: tuple[float, ...] = setup.GAIN_SWEEP_PER_S,
    ds: str = "hand-shaped",
) -> dict[str, Any]:
    """Every location × controller × seed, on an arm with `joint_friction` (None: without),
    with the task DS of kind `ds`, then (the hand-shaped DS only) the same at each of `gains`
    [1/s] other than the experiment's; writes the outputs into `out` and returns results."""
    if ds != "hand-shaped":
        gains = ()  # the gain is the hand-shaped DS's
    out.mkdir(parents=True, exist_ok=True)
    robot = RobotModel()
    records: dict[tuple[str, str], list[setup.RunRecord]] = {}
    table: dict[str, dict[str, Any]] = {}
    started = time.monotonic()
    total = len(locations) * len(setup.CONTROLLERS) * runs
    done = 0
    for location in locations:
        scene = out / f"scene-{location.name}.xml"
        scene.write_text(setup.scene_xml(location))
        table[location.name] = {
            "slot_y_m": location.slot_y_m,
            "attractor_m": [round(float(v), 4) for v in setup.attractor(location)],
            "seated_flange_m": [round(float(v), 4) for v in setup.slot_target(location)],
        }
        for controller in setup.CONTROLLERS:
            runs_here = []
            for seed in range(runs):
                record = setup.run_one(
                    location, controller, seed, seconds, robot, scene, joint_friction, ds=ds
                )
                runs_here.append(record)
                done += 1
                if progress is not None:
                    progress(
                        f"{location.name} {controller} seed {seed}: {done}/{total} runs, "
                        f"{time.monotonic() - started:.0f} s"
                    )
            records[(location.name, controller)] = runs_here
            per_run = [setup.figures(r, location, 1e-3) for r in runs_here]
            table[location.name][controller] = _aggregate(per_run)
        scene.unlink()  # rebuilt from the code on every run; not an output
    results = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": COMMAND if ds == "hand-shaped" else f"{COMMAND} --ds {ds}",
        "runs_per_location_and_controller": runs,
        "seconds_per_run": seconds,
        "controllers": setup.CONTROLLERS,
        "joint_friction": friction_record(joint_friction),
        "task_ds": _learned_ds_record()
        if ds == "learned"
        else {
            "kind": ds,
            "approach_rate_per_s": setup.APPROACH_RATE_PER_S,
            "crossing_ratio": setup.CROSSING_RATIO,
            "lift_rotation": {
                "angle_rad": setup.LIFT_ANGLE_RAD,
                "radius_m": setup.LIFT_RADIUS_M,
                "center_ahead_of_start_m": setup.LIFT_CENTER_AHEAD_M,
            },
            "start_center_m": list(setup.START_CENTER_M),
        },
        "locations": table,
        "findings": findings(table),
        "gain_sweep": gain_sweep(
            gains, runs, seconds, locations, joint_friction, table, progress, started
        ),
    }
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    trajectory_figure(records, locations, out / "trajectories.png")
    force_figure(records, locations, out / "forces.png")
    write_readme(results, out / "README.md")
    return results


def _learned_ds_record() -> dict[str, Any]:
    from pds.server.experiments import plate_demonstrations as demos

    return {
        "kind": "learned",
        "method": "lmds",
        "demonstrations": "server/experiments/plate_reach_demonstrations/<location>.csv",
        "procedure": {
            "starts_yz_of_half_ranges": [list(start) for start in demos.STARTS_YZ],
            "clearance_m": demos.CLEARANCE_M,
            "mean_speed_m_s": demos.MEAN_SPEED_M_S,
        },
        "start_center_m": list(setup.START_CENTER_M),
    }


def gain_sweep(
    gains: tuple[float, ...],
    runs: int,
    seconds: float,
    locations: tuple[setup.Location, ...],
    joint_friction: JointFriction | None,
    table: dict[str, dict[str, Any]],
    progress: Callable[[str], None] | None,
    started: float,
) -> list[dict[str, Any]]:
    """Per gain, location and controller: the aggregate of `runs` seeded runs. The
    experiment's own gain is taken from `table`, and is always among them; the others are
    run in worker processes. No gains: no sweep."""
    if not gains:
        return []
    gains = tuple(sorted({*gains, setup.APPROACH_RATE_PER_S}))
    jobs = [
        (gain, location, controller, seed)
        for gain in gains
        if gain != setup.APPROACH_RATE_PER_S
        for location in locations
        for controller in setup.CONTROLLERS
        for seed in range(runs)
    ]
    figures: dict[tuple[float, str, str], list[dict[str, Any]]] = {}
    if jobs:
        with concurrent.futures.ProcessPoolExecutor(SWEEP_WORKERS) as pool:
            futures = {
                pool.submit(
                    _sweep_run, gain, location, controller, seed, seconds, joint_friction
                ): (
                    gain,
                    location.name,
                    controller,
                )
                for gain, location, controller, seed in jobs
            }
            for done, future in enumerate(concurrent.futures.as_completed(futures), 1):
                figures.setdefault(futures[future], []).append(future.result())
                if progress is not None:
                    progress(
                        f"gain sweep: {done}/{len(jobs)} runs, {time.monotonic() - started:.0f} s"
                    )
    rows = []
    for gain in gains:
        for location in locations:
            for controller in setup.CONTROLLERS:
                if gain == setup.APPROACH_RATE_PER_S:
                    row = table[location.name][controller]
                else:
                    per_run = sorted(
                        figures[(gain, location.name, controller)], key=lambda r: r["seed"]
                    )
                    row = _aggregate(per_run)
                rows.append(
                    {
                        "approach_rate_per_s": gain,
                        "location": location.name,
                        "controller": controller,
                        **{k: v for k, v in row.items() if k != "per_run"},
                    }
                )
    return rows


def _sweep_run(
    gain: float,
    location: setup.Location,
    controller: str,
    seed: int,
    seconds: float,
    joint_friction: JointFriction | None,
) -> dict[str, Any]:
    """One run of the gain sweep, in a worker process: its figures only."""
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
            joint_friction,
            approach_rate=gain,
        )
    return setup.figures(record, location, 1e-3)


def friction_record(joint_friction: JointFriction | None) -> dict[str, Any] | None:
    """The simulated arm's joint friction as the results record it (None: without)."""
    if joint_friction is None:
        return None
    return {
        "coulomb_Nm": [round(v, 6) for v in joint_friction.coulomb_Nm],
        "viscous_Nms_per_rad": list(joint_friction.viscous_Nms_per_rad),
        "stiction_impedance": STICTION_IMPEDANCE,
        "source": joint_friction.source,
    }


def _aggregate(per_run: list[dict[str, Any]]) -> dict[str, Any]:
    def stats(key: str) -> dict[str, float]:
        values = np.array([run[key] for run in per_run], dtype=float)
        return {
            "mean": round(float(values.mean()), 5),
            "min": round(float(values.min()), 5),
            "max": round(float(values.max()), 5),
        }

    return {
        "placed": sum(bool(run["placed"]) for run in per_run),
        "runs": len(per_run),
        "mean_deviation_m": stats("mean_deviation_m"),
        "max_deviation_m": stats("max_deviation_m"),
        "impact_force_N": stats("impact_force_N"),
        "peak_contact_force_N": stats("peak_contact_force_N"),
        "final_contact_force_N": stats("final_contact_force_N"),
        "pre_contact_plate_yaw_deg": stats("pre_contact_plate_yaw_deg"),
        "final_plate_yaw_deg": stats("final_plate_yaw_deg"),
        "impact_from": {
            direction: sum(run["impact_direction"] == direction for run in per_run)
            for direction in ("above", "side")
        }
        | {"none": sum(run["impact_direction"] is None for run in per_run)},
        "max_passivity_residual_J": max(run["max_passivity_residual_J"] for run in per_run),
        "max_residual_drawup_J": max(run["max_residual_drawup_J"] for run in per_run),
        "max_independent_drawup_J": _largest(run["max_independent_drawup_J"] for run in per_run),
        "max_simulator_energy_error_J": _largest(
            run["max_simulator_energy_error_J"] for run in per_run
        ),
        "friction_dissipated_J": stats("friction_dissipated_J"),
        "passivity_tolerance_J": min(run["passivity_tolerance_J"] for run in per_run),
        "passive_runs": sum(bool(run["passive"]) for run in per_run),
        "per_run": per_run,
    }


def _largest(values: Iterable[float | None]) -> float | None:
    """The largest of the figures a run has (None where none has it)."""
    present = [value for value in values if value is not None]
    return max(present) if present else None


def _figure(value: float | None) -> str:
    return "—" if value is None else f"{value:.3g}"


FINDINGS = {
    "A_keeps_the_shape": "A respects the shape of the motion (smaller mean deviation from the "
    "nominal curve than B)",
    "A_places_the_plate": "A places the plate correctly (every run at the location)",
    "A_presses_less_after_impact": "A has the lower contact force after impact (final force)",
}


def findings(table: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The paper's three findings, location by location, each with the numbers it rests on,
    and the plate's yaw just before first contact, per run."""
    names = [name for name in table if "A" in table[name]]
    result: dict[str, Any] = {key: {} for key in FINDINGS}
    result["pre_contact_yaw_deg"] = {}
    for name in names:
        a, b = table[name]["A"], table[name]["B"]
        a_dev, b_dev = a["mean_deviation_m"]["mean"], b["mean_deviation_m"]["mean"]
        result["A_keeps_the_shape"][name] = {
            "reproduced": a_dev < b_dev,
            "A_mean_deviation_mm": round(1e3 * a_dev, 2),
            "B_mean_deviation_mm": round(1e3 * b_dev, 2),
        }
        result["A_places_the_plate"][name] = {
            "reproduced": a["placed"] == a["runs"],
            "A_placed": a["placed"],
            "B_placed": b["placed"],
            "runs": a["runs"],
        }
        a_force, b_force = a["final_contact_force_N"]["mean"], b["final_contact_force_N"]["mean"]
        result["A_presses_less_after_impact"][name] = {
            "reproduced": a_force < b_force,
            "A_final_force_N": round(a_force, 3),
            "B_final_force_N": round(b_force, 3),
        }
        result["pre_contact_yaw_deg"][name] = {
            controller: [run["pre_contact_plate_yaw_deg"] for run in row["per_run"]]
            for controller, row in (("A", a), ("B", b))
        }
    return result


# -- figures ----------------------------------------------------------------------------------


def trajectory_figure(
    records: dict[tuple[str, str], list[setup.RunRecord]],
    locations: tuple[setup.Location, ...],
    path: Path,
) -> None:
    """YZ paths (solid) against the nominal DS curves from the same starts (dotted), with the
    rack's walls and base; one row per location, A left and B right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    figure, axes = plt.subplots(
        len(locations), 2, figsize=(10, 3.6 * len(locations)), squeeze=False, sharex=True
    )
    for row, location in enumerate(locations):
        for column, controller in enumerate(setup.CONTROLLERS):
            axis = axes[row][column]
            for record in records[(location.name, controller)]:
                ee = record.result.log.data["ee_position"]
                (line,) = axis.plot(ee[:, 1], ee[:, 2], lw=1.2)
                axis.plot(
                    record.nominal_m[:, 1], record.nominal_m[:, 2], ":", color=line.get_color()
                )
            _draw_rack(axis, location, Rectangle)
            goal = setup.attractor(location)
            start = setup.START_CENTER_M
            # The straight line a shortcut would take: into the side of the rack.
            axis.plot([start[1], goal[1]], [start[2], goal[2]], "--", color="0.45", lw=0.8)
            axis.plot(*goal[1:], "k+", ms=10)
            axis.set_title(f"{location.name}, controller {controller}", fontsize=10)
            axis.set_aspect("equal")
            axis.set_ylabel("z of the flange [m]")
            if row == len(locations) - 1:
                axis.set_xlabel("y [m]")
    figure.suptitle(
        "Flange paths in the YZ plane from the same starts: actual (solid) and nominal DS "
        "curve (dotted);\nrack walls in grey as seen by the flange (shifted up by the plate); "
        "dashed: the straight line from the start region's centre to the attractor (+)",
        fontsize=9,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _draw_rack(axis: Any, location: setup.Location, rectangle: Any) -> None:
    # Drawn where the flange is when the plate's lower edge meets them.
    lift = setup.PLATE_BOTTOM_BELOW_FLANGE_M
    for y in setup.wall_positions(location):
        axis.add_patch(
            rectangle(
                (y - setup.WALL_THICKNESS_M / 2, setup.BASE_TOP_Z_M + lift),
                setup.WALL_THICKNESS_M,
                setup.WALL_HEIGHT_M,
                color="0.6",
            )
        )
    axis.axhline(setup.BASE_TOP_Z_M + lift, color="0.6", lw=1)


def force_figure(
    records: dict[tuple[str, str], list[setup.RunRecord]],
    locations: tuple[setup.Location, ...],
    path: Path,
) -> None:
    """Plate–rack contact force norm over time: every run raw (grey) and their moving
    average (black); one row per location, A left and B right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(
        len(locations), 2, figsize=(10, 2.8 * len(locations)), squeeze=False, sharey=True
    )
    window = round(MOVING_AVERAGE_S / 1e-3)
    kernel = np.ones(window) / window
    for row, location in enumerate(locations):
        for column, controller in enumerate(setup.CONTROLLERS):
            axis = axes[row][column]
            for record in records[(location.name, controller)]:
                force = record.contact_force_N
                time_s = np.arange(force.size) * 1e-3
                axis.plot(time_s, force, color="0.75", lw=0.6)
                axis.plot(time_s, np.convolve(force, kernel, mode="same"), color="k", lw=1.0)
            axis.set_title(f"{location.name}, controller {controller}", fontsize=10)
            axis.set_ylabel("‖contact force‖ [N]")
            if row == len(locations) - 1:
                axis.set_xlabel("time [s]")
    figure.suptitle(
        f"Plate–rack contact force: raw (grey) and {MOVING_AVERAGE_S * 1e3:g} ms moving "
        "average (black)",
        fontsize=9,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


# -- the README ---------------------------------------------------------------------------------

DISCUSSION_HEADING = "## Discussion"


def write_readme(results: dict[str, Any], path: Path) -> None:
    """The table and the findings; a `## Discussion` section already in `path` is kept."""
    kept = ""
    if path.exists():
        previous = path.read_text()
        if DISCUSSION_HEADING in previous:
            kept = previous[previous.index(DISCUSSION_HEADING) :]
    lines = [
        "# Plate insertion into a dish rack: passive DS (A) against open-loop impedance (B)",
        "",
        "The experiment of Kronander & Billard, section V, in simulation "
        "(`server/experiments/plate_insertion.py` says how it is built). Regenerate:",
        "",
        "```sh",
        f".venv/bin/{results['command']}",
        "```",
        "",
        f"{results['runs_per_location_and_controller']} runs per location and controller from "
        f"seeded starts, {results['seconds_per_run']:g} s each; written "
        f"{results['date']}. {_friction_line(results.get('joint_friction'))} Figures: "
        "`trajectories.png` (YZ paths against the nominal DS curves), `forces.png` (contact "
        "force, raw and moving average). Every number below is in `results.json`, per run too.",
        "",
        "| location | controller | placed | mean deviation [mm] | max deviation [mm] | "
        "impact force [N] | peak force [N] | final force [N] | impact from (above/side/none) | "
        "plate yaw before contact [°] | final plate yaw [°] | "
        "largest rise of the residual over an interval [J] (tolerance) | independent audit's "
        "[J] | simulator's energy error [J] | friction dissipated [J] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, location in results["locations"].items():
        for controller in ("A", "B"):
            row = location.get(controller)
            if row is None:
                continue
            lines.append(
                f"| {name} | {controller} | {row['placed']}/{row['runs']} | "
                f"{_mm(row['mean_deviation_m'])} | {_mm(row['max_deviation_m'])} | "
                f"{_range(row['impact_force_N'])} | {_range(row['peak_contact_force_N'])} | "
                f"{_range(row['final_contact_force_N'])} | {_impacts(row)} | "
                f"{_range(row['pre_contact_plate_yaw_deg'])} | "
                f"{_range(row['final_plate_yaw_deg'])} | "
                f"{row['max_residual_drawup_J']:.3g} ({row['passivity_tolerance_J']:.3g}) | "
                f"{_figure(row['max_independent_drawup_J'])} | "
                f"{_figure(row['max_simulator_energy_error_J'])} | "
                f"{_range(row['friction_dissipated_J'])} |"
            )
    found = results["findings"]
    lines += [
        "",
        "Means over the runs, (min–max) after them. Deviation: distance of each flange "
        "position to the nominal DS curve from the same start. Impact force: the largest "
        "plate–rack contact force in the first 50 ms of contact; final force: its mean over "
        "the last 0.5 s. Plate yaw: the angle between the plate's plane and the walls, in the "
        "tick before the first plate–rack contact (at the end where there was none) and at the "
        "end. Impact from: above when the first contact's normal is closer to vertical than "
        "to horizontal (a wall's top, the base), the side otherwise (a wall's face), — without "
        "contact. Contact forces are MuJoCo's (mj_contactForce) after each step.",
        "",
        "## The paper's findings, checked",
        "",
    ]
    for key, statement in FINDINGS.items():
        by_location = found[key]
        verdicts = {name: entry["reproduced"] for name, entry in by_location.items()}
        numbers = "; ".join(
            f"{name}: {_finding_numbers(key, entry)}" for name, entry in by_location.items()
        )
        lines.append(f"- {statement}: {_verdicts(verdicts)} ({numbers}).")
    sweep = results.get("gain_sweep") or []
    if len({row["approach_rate_per_s"] for row in sweep}) > 1:
        lines += [
            "",
            "## The DS's gain, swept",
            "",
            f"The same runs with the DS's rate of convergence in height (the experiment's "
            f"{results['task_ds']['approach_rate_per_s']:g} /s) in its place; everything else "
            "as above.",
            "",
            "| gain [1/s] | location | controller | placed | mean deviation [mm] | final force "
            "[N] | pre-contact yaw [°] | impact from (above/side/none) | passive runs |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for row in sweep:
            lines.append(
                f"| {row['approach_rate_per_s']:g} | {row['location']} | {row['controller']} | "
                f"{row['placed']}/{row['runs']} | {_mm(row['mean_deviation_m'])} | "
                f"{_range(row['final_contact_force_N'])} | "
                f"{_range(row['pre_contact_plate_yaw_deg'])} | {_impacts(row)} | "
                f"{row['passive_runs']}/{row['runs']} |"
            )
    lines.append("")
    path.write_text("\n".join(lines) + "\n" + (kept or f"{DISCUSSION_HEADING}\n\n(to write)\n"))


def _friction_line(friction: dict[str, Any] | None) -> str:
    if friction is None:
        return "The simulated arm had no joint friction (`--no-joint-friction`)."
    coulomb = ", ".join(f"{v:.3g}" for v in friction["coulomb_Nm"])
    return (
        f"The simulated arm had joint friction, Coulomb {coulomb} N·m on joints 1–7 "
        '(docs/robots.md, "Joint friction"); its dissipation is metered and booked apart '
        "(docs/energy-audit.md)."
    )


def _impacts(row: dict[str, Any]) -> str:
    """The row's impact directions, as above/side/none counts."""
    impact = row["impact_from"]
    return f"{impact['above']}/{impact['side']}/{impact['none']}"


def _finding_numbers(key: str, entry: dict[str, Any]) -> str:
    if key == "A_keeps_the_shape":
        return f"A {entry['A_mean_deviation_mm']:.1f} mm, B {entry['B_mean_deviation_mm']:.1f} mm"
    if key == "A_places_the_plate":
        return f"A {entry['A_placed']}/{entry['runs']}, B {entry['B_placed']}/{entry['runs']}"
    return f"A {entry['A_final_force_N']:.2f} N, B {entry['B_final_force_N']:.2f} N"


def _mm(stats: dict[str, float]) -> str:
    return f"{1e3 * stats['mean']:.1f} ({1e3 * stats['min']:.1f}–{1e3 * stats['max']:.1f})"


def _range(stats: dict[str, float]) -> str:
    return f"{stats['mean']:.1f} ({stats['min']:.1f}–{stats['max']:.1f})"


def _verdicts(by_location: dict[str, bool]) -> str:
    held = [name for name, ok in by_location.items() if ok]
    if len(held) == len(by_location):
        return "**reproduced** at every location"
    if not held:
        return "**not reproduced** at any location"
    return f"**partly**: at {', '.join(held)} only"
