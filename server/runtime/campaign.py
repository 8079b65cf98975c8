"""The passivity campaign (`pds sweep`): many seeded scenarios, each judged by the per-interval
verdict and the independent audit, in parallel worker processes or on a Ray cluster.

Its verdict holds when every passive-DS run passes both audits, every negative control is
flagged, and no run failed to run. The output folder gets:

- `runs.parquet`: one row per run (its verdict, figures, and the scenario as JSON);
- `summary.json` and `summary.md`: counts, worst figures, wall time and runs/s;
- `campaign.png`: every run's per-interval drawup, by controller, against the tolerance.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from pds.server.runtime.campaign_scenarios import (
    BASELINE,
    BYPASSED,
    PASSIVE_DS,
    Scenario,
)

RUNS_FILE = "runs.parquet"
SUMMARY_JSON = "summary.json"
SUMMARY_MD = "summary.md"
FIGURE_FILE = "campaign.png"

CONVERGED_M = 0.01
"""A passive-DS run whose end effector ends within this of its attractor converged [m]
(reported, not part of the verdict: a run may end while still on its way)."""

Row = dict[str, Any]
ProgressCallback = Callable[[int, int, Row], None]

# Figures of a run's summary that the table keeps, as they are.
_FIGURES = (
    "passive",
    "ledger_passive",
    "independent_passive",
    "max_passivity_residual_J",
    "max_residual_drawup_J",
    "max_independent_drawup_J",
    "max_port_bound_J",
    "max_simulator_energy_error_J",
    "max_closure_gap_J",
    "max_tank_difference_J",
    "passivity_tolerance_J",
    "tank_deficit_J",
    "tank_min_J",
    "tank_max_J",
    "energy_supplied_J",
    "energy_dissipated_J",
    "energy_generated_J",
    "final_position_error_m",
    "torque_limited_ticks",
    "rate_limit_yield_ticks",
    "constraint_active_ticks",
    "constraint_work_J",
    "min_joint_limit_margin_rad",
    "realtime_factor",
)

# The audit figures whose worst value over the passive-DS runs the summary reports.
_WORST_FIGURES = (
    "max_residual_drawup_J",
    "max_independent_drawup_J",
    "max_port_bound_J",
    "max_simulator_energy_error_J",
    "max_closure_gap_J",
    "max_tank_difference_J",
    "tank_deficit_J",
)

_WORKER_ROBOT: Any = None


def _robot() -> Any:
    """The worker's robot model, loaded once per process."""
    global _WORKER_ROBOT
    if _WORKER_ROBOT is None:
        from pds.server.control.robot_model import RobotModel

        _WORKER_ROBOT = RobotModel()
    return _WORKER_ROBOT


def run_scenario(scenario: Scenario) -> Row:
    """Run one scenario in lockstep with MuJoCo and return its row. Never raises: a scenario
    that fails to load or run is a row with its `error`."""
    from pds.protocol.perturbation import PerturbationFile
    from pds.protocol.task import task_from_document
    from pds.server.runtime.lockstep import TaskChange, run_lockstep
    from pds.sim_backend.mujoco_backend import MujocoBackend

    row: Row = {
        "index": scenario.index,
        "seed": scenario.seed,
        "family": scenario.family,
        "controller": scenario.controller,
        "negative_control": scenario.negative_control,
        "seconds": scenario.seconds,
        "changes_asked": len(scenario.changes),
        "scenario_json": json.dumps(scenario.as_json(), separators=(",", ":")),
    }
    started = time.perf_counter()
    try:
        # A notional task file in the working folder: public models are named by absolute path.
        anchor = Path.cwd() / "scenario.yaml"
        task = task_from_document(scenario.task, anchor)
        changes = [
            TaskChange(at, task_from_document(document, anchor))
            for at, document in scenario.changes
        ]
        perturbation = PerturbationFile.model_validate(scenario.perturbation)
        result = run_lockstep(
            task, perturbation, scenario.seconds, MujocoBackend(), _robot(), changes=changes
        )
    except Exception as err:  # one scenario's failure is a row, not the campaign's end
        row["error"] = "".join(traceback.format_exception_only(err)).strip()
        row["wall_time_s"] = time.perf_counter() - started
        return row
    summary = result.summary
    row.update({name: summary.get(name) for name in _FIGURES})
    row["changes_made"] = sum(change["made_s"] is not None for change in summary["changes"])
    row["verdict_reasons"] = "; ".join(summary["verdict_reasons"])
    row["warnings"] = "; ".join(summary["model_warnings"])
    row["error"] = ""
    row["wall_time_s"] = time.perf_counter() - started
    return row


def _run_in_processes(
    scenarios: Sequence[Scenario], workers: int, progress: ProgressCallback | None
) -> list[Row]:
    rows: list[Row] = []
    if workers <= 1:
        for scenario in scenarios:
            rows.append(run_scenario(scenario))
            if progress is not None:
                progress(len(rows), len(scenarios), rows[-1])
        return rows
    # spawn, not fork: each worker imports MuJoCo and pinocchio cleanly. The pool is
    # terminated on the way out, so an interrupted campaign leaves no worker running.
    pool = get_context("spawn").Pool(processes=workers)
    try:
        for row in pool.imap_unordered(run_scenario, scenarios):
            rows.append(row)
            if progress is not None:
                progress(len(rows), len(scenarios), row)
        pool.close()
    finally:
        pool.terminate()
        pool.join()
    return rows


def _run_on_ray(
    scenarios: Sequence[Scenario], address: str, progress: ProgressCallback | None
) -> list[Row]:
    """The same scenarios as Ray tasks on the cluster at `address` ("local" starts one here)."""
    try:
        import ray
    except ImportError as err:
        raise RuntimeError(
            "--ray needs Ray: pip install 'pds[ray]' (or 'ray>=2.9') on every node"
        ) from err
    ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(run_scenario)
        pending = [remote.remote(scenario) for scenario in scenarios]
        rows: list[Row] = []
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            rows.append(ray.get(done[0]))
            if progress is not None:
                progress(len(rows), len(scenarios), rows[-1])
        return rows
    finally:
        ray.shutdown()


def run_campaign(
    scenarios: Sequence[Scenario],
    workers: int = 1,
    ray_address: str | None = None,
    progress: ProgressCallback | None = None,
) -> tuple[list[Row], float]:
    """Run every scenario; (rows in index order, wall time [s])."""
    started = time.perf_counter()
    if ray_address is not None:
        rows = _run_on_ray(scenarios, ray_address, progress)
    else:
        rows = _run_in_processes(scenarios, workers, progress)
    rows.sort(key=lambda row: int(row["index"]))
    return rows, time.perf_counter() - started


def _flagged(row: Row) -> bool:
    return not row.get("error") and row.get("passive") is False


def _passes(row: Row) -> bool:
    return (
        not row.get("error") and bool(row.get("passive")) and bool(row.get("independent_passive"))
    )


def _worst(rows: Iterable[Row], name: str) -> float | None:
    values = [float(row[name]) for row in rows if row.get(name) is not None]
    return max(values) if values else None


def summarize(rows: Sequence[Row], wall_time_s: float, workers: str) -> dict[str, Any]:
    """The campaign's verdict and figures."""
    passive_ds = [row for row in rows if row["controller"] == PASSIVE_DS]
    negatives = [row for row in rows if row["negative_control"]]
    errors = [row for row in rows if row.get("error")]
    failing = [row["index"] for row in passive_ds if not row.get("error") and not _passes(row)]
    missed = [row["index"] for row in negatives if not row.get("error") and not _flagged(row)]
    ran = [row for row in passive_ds if not row.get("error")]
    converged = [row for row in ran if float(row["final_position_error_m"]) < CONVERGED_M]
    by_family: dict[str, dict[str, int]] = {}
    for row in passive_ds:
        counts = by_family.setdefault(row["family"], {"runs": 0, "passed": 0})
        counts["runs"] += 1
        counts["passed"] += _passes(row)
    crossed = [row for row in ran if int(row.get("constraint_active_ticks") or 0) > 0]
    summary: dict[str, Any] = {
        "verdict": not failing and not missed and not errors,
        "scenarios": len(rows),
        "seed": rows[0]["seed"] if rows else None,
        "passive_ds_runs": len(passive_ds),
        "passive_ds_passed": sum(_passes(row) for row in passive_ds),
        "passive_ds_failing": failing,
        "negative_controls": {
            kind: {
                "runs": sum(row["controller"] == kind for row in negatives),
                "flagged": sum(row["controller"] == kind and _flagged(row) for row in negatives),
            }
            for kind in (BASELINE, BYPASSED)
        },
        "negative_controls_missed": missed,
        "errors": [{"index": row["index"], "error": row["error"]} for row in errors],
        "by_family": by_family,
        "with_changes": sum(int(row.get("changes_made") or 0) > 0 for row in ran),
        "converged_within_m": CONVERGED_M,
        "passive_ds_converged": len(converged),
        "passive_ds_crossing_a_joint_limit": len(crossed),
        "passive_ds_with_model_warnings": sum(bool(row.get("warnings")) for row in ran),
        "worst_passive_ds": {name: _worst(ran, name) for name in _WORST_FIGURES},
        "least_flagged_negative_drawup_J": min(
            (float(row["max_residual_drawup_J"]) for row in negatives if _flagged(row)),
            default=None,
        ),
        "wall_time_s": wall_time_s,
        "runs_per_s": len(rows) / wall_time_s if wall_time_s > 0 else math.nan,
        "simulated_s": sum(float(row["seconds"]) for row in rows),
        "workers": workers,
        "machine": f"{os.cpu_count()} CPUs",
    }
    return summary


def _markdown(summary: dict[str, Any], command: str) -> str:
    def figure(value: float | None) -> str:
        return "—" if value is None else f"{value:.3g}"

    worst = summary["worst_passive_ds"]
    lines = [
        "# Passivity campaign",
        "",
        f"`{command}`",
        "",
        f"**Verdict: {'holds' if summary['verdict'] else 'FAILS'}.** "
        f"{summary['scenarios']} scenarios (seed {summary['seed']}) in "
        f"{summary['wall_time_s']:.0f} s, {summary['runs_per_s']:.2f} runs/s "
        f"({summary['workers']}, {summary['machine']}), {summary['simulated_s']:.0f} s simulated.",
        "",
        "| | runs | passed both audits / flagged |",
        "|---|---|---|",
        f"| passive DS | {summary['passive_ds_runs']} | {summary['passive_ds_passed']} |",
    ]
    for kind, counts in summary["negative_controls"].items():
        lines.append(f"| negative control: {kind} | {counts['runs']} | {counts['flagged']} |")
    lines += ["", "| passive-DS family | runs | passed |", "|---|---|---|"]
    for family, counts in sorted(summary["by_family"].items()):
        lines.append(f"| {family} | {counts['runs']} | {counts['passed']} |")
    lines += [
        "",
        "Worst passive-DS figures over all runs:",
        "",
        f"- drawup of the ledger's residual: {figure(worst['max_residual_drawup_J'])} J; of the "
        f"independent residual: {figure(worst['max_independent_drawup_J'])} J",
        f"- port bound T + P − W(0) − S: {figure(worst['max_port_bound_J'])} J",
        f"- simulator energy error: {figure(worst['max_simulator_energy_error_J'])} J; closure "
        f"gap: {figure(worst['max_closure_gap_J'])} J; tank recomputed vs the controller's: "
        f"{figure(worst['max_tank_difference_J'])} J; deficit: {figure(worst['tank_deficit_J'])} J",
        f"- the smallest drawup among flagged negative controls: "
        f"{figure(summary['least_flagged_negative_drawup_J'])} J",
        "",
        f"{summary['with_changes']} passive-DS runs switched task or gains mid-run. "
        f"{summary['passive_ds_converged']} of {summary['passive_ds_runs']} ended within "
        f"{summary['converged_within_m'] * 1000:.0f} mm of their attractor (not part of the "
        f"verdict). {summary['passive_ds_crossing_a_joint_limit']} touched a hard joint limit; "
        f"{summary['passive_ds_with_model_warnings']} had a model-sanity warning.",
    ]
    if summary["passive_ds_failing"]:
        lines += ["", f"Failing passive-DS runs: {summary['passive_ds_failing']}"]
    if summary["negative_controls_missed"]:
        lines += ["", f"Negative controls not flagged: {summary['negative_controls_missed']}"]
    if summary["errors"]:
        lines += ["", f"Runs that failed to run: {len(summary['errors'])}"]
        lines += [f"- {e['index']}: {e['error']}" for e in summary["errors"][:20]]
    return "\n".join(lines) + "\n"


def _table(rows: Sequence[Row]) -> Any:
    import pyarrow as pa

    names: list[str] = []
    for row in rows:
        names += [name for name in row if name not in names]
    columns = {name: [row.get(name) for row in rows] for name in names}
    return pa.table(columns)


def _figure(rows: Sequence[Row], path: Path, tolerance_J: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    floor = 1e-16
    groups = [
        (PASSIVE_DS, "passive DS", "tab:blue"),
        (BASELINE, "baseline (negative control)", "tab:red"),
        (BYPASSED, "tank bypassed (negative control)", "tab:orange"),
    ]
    figure, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    for kind, label, color in groups:
        chosen = [row for row in rows if row["controller"] == kind and not row.get("error")]
        if not chosen:
            continue
        indices = [row["index"] for row in chosen]
        drawups = [max(float(row["max_residual_drawup_J"]), floor) for row in chosen]
        independent = [max(float(row["max_independent_drawup_J"]), floor) for row in chosen]
        left.scatter(indices, drawups, s=6, color=color, label=f"{label} ({len(chosen)})")
        right.scatter(drawups, independent, s=6, color=color, label=label)
    for axis in (left, right):
        axis.set_yscale("log")
        axis.axhline(tolerance_J, color="k", linestyle="--", linewidth=1)
    left.set_xlabel("scenario")
    left.set_ylabel("largest rise of the residual over any interval [J]")
    left.set_title(f"per-interval drawup (dashed: tolerance {tolerance_J:g} J; 0 shown at 1e-16)")
    left.legend(loc="center right", fontsize=8)
    right.set_xscale("log")
    right.set_xlabel("ledger's drawup [J]")
    right.set_ylabel("independent audit's drawup [J]")
    right.axvline(tolerance_J, color="k", linestyle="--", linewidth=1)
    right.set_title("ledger vs independent audit")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def write_campaign(
    rows: Sequence[Row], summary: dict[str, Any], out: Path, command: str, figure: bool = True
) -> None:
    """Write the table, the summary and the figure to `out` (replaced whole, atomically)."""
    import pyarrow.parquet as pq

    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        pq.write_table(_table(rows), staging / RUNS_FILE)
        (staging / SUMMARY_JSON).write_text(json.dumps({**summary, "command": command}, indent=2))
        (staging / SUMMARY_MD).write_text(_markdown(summary, command))
        if figure:
            tolerances = [float(r["passivity_tolerance_J"]) for r in rows if not r.get("error")]
            _figure(rows, staging / FIGURE_FILE, min(tolerances, default=0.01))
        if out.exists():
            shutil.rmtree(out)
        staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


class ProgressLine:
    """A one-line progress report on stderr (done/total, runs/s, time left, failures so far),
    and a line for each run that breaks the campaign's verdict, as it comes in."""

    def __init__(self, stream: Any = sys.stderr) -> None:
        self._stream = stream
        self._started = time.perf_counter()
        self._failing = 0
        self._last = 0.0
        self._interactive = bool(getattr(stream, "isatty", lambda: False)())

    def __call__(self, done: int, total: int, row: Row) -> None:
        failed = bool(row.get("error")) or (row["controller"] == PASSIVE_DS and not _passes(row))
        missed = bool(row["negative_control"]) and not row.get("error") and not _flagged(row)
        if failed or missed:
            self._failing += 1
            what = row.get("error") or row.get("verdict_reasons") or "not flagged"
            print(
                f"scenario {row['index']} ({row['family']}, {row['controller']}): {what}",
                file=self._stream,
                flush=True,
            )
        now = time.perf_counter()
        if done < total and now - self._last < (0.5 if self._interactive else 10.0):
            return
        self._last = now
        elapsed = now - self._started
        rate = done / elapsed if elapsed > 0 else 0.0
        left = (total - done) / rate if rate > 0 else math.inf
        bar = "#" * int(30 * done / total) + "." * (30 - int(30 * done / total))
        text = (
            f"[{bar}] {done}/{total}  {rate:.2f} runs/s  {left:.0f} s left  {self._failing} failing"
        )
        end = "\r" if self._interactive and done < total else "\n"
        print(text, end=end, file=self._stream, flush=True)


def scenarios_for(
    count: int,
    seed: int,
    public_models: Path | None,
    seconds: float,
    only: Sequence[int] = (),
    learned_models: Path | None = None,
) -> Iterator[Scenario]:
    """The campaign's scenarios (or only those of `only`)."""
    from pds.server.runtime.campaign_scenarios import scenario

    for index in only or range(count):
        yield scenario(index, seed, public_models, seconds, learned_models)
