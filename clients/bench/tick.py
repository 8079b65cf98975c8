"""`pds bench tick`: controller and lockstep tick timing, with the machine described.

Figures (medians and percentiles over every tick of a run; wall clock, so the machine's load
shows in them — compare ratios within one run, not absolute values across runs):

- controller_p50_us / p99: pinocchio kinematics and dynamics + DS + damping + tank + torque
  mapping + limits, for a linear DS and an LPV-DS with K = 5, 7-DoF arm;
- mj_step_p50_us: the MuJoCo backend's write + step of the same arm (RK4, 1 ms), same run;
- mj_step_linear_friction_run_p50_us, tick_linear_friction_p50_us: the linear task again, on
  the arm with its joint friction (the friction-loss constraints, and the metering of the
  friction's work after each step);
- realtime_factor: simulated time / wall time of the whole lockstep tick (audit and log included);
- controller_contact_p50_us, mj_step_contact_run_p50_us, contact_to_linear_tick_ratio: the
  polishing task of examples/tasks/polish_table.yaml (a limit cycle carried onto the table of
  `--scene table`, pressing 10 N), whose step senses the contact force and meters the contacts'
  work by the simulator's energy balance; the ratio is its tick's p50 over the linear task's;
- controller_linear_numpy_p50_us, controller_numpy_to_compiled_ratio: the linear task again
  with the tick's numpy reference in place of the compiled kernel (tick_kernel.py), the
  baseline measured in the same run;
- peak_rss_mb: peak resident memory of a separate process running six times a timed run (60 s
  at the default 10 s) of the linear task with logging, as `pds sim` does.
"""

from __future__ import annotations

import contextlib
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pds.clients.bench.record import append_to_record, describe_machine, record_date
from pds.protocol.perturbation import PerturbationFile
from pds.protocol.robots import IIWA14
from pds.protocol.task import TaskSpec, load_task
from pds.server.control import tick_kernel
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend

_ATTRACTOR = np.array([0.55, 0.0, 0.35])
_START = [0.55, 0.25, 0.55]
RSS_RUN_FACTOR = 6.0
"""The peak-RSS run is this many times as long as each timed run."""
CONTACT_TASK = Path(__file__).resolve().parents[2] / "examples" / "tasks" / "polish_table.yaml"
"""The polishing task (examples/ ships with the repository, not with the package)."""
CONTROLLER_TO_STEP_TARGET = 1.0
REALTIME_FACTOR_TARGET = 20.0


def _linear_task() -> TaskSpec:
    a = np.array([[-1.5, 0.0, 0.0], [0.0, -1.5, -2.0], [0.0, 2.0, -1.5]])
    return TaskSpec.model_validate(
        {
            "name": "bench-linear",
            "ds": {"type": "linear", "A": a.tolist(), "attractor": _ATTRACTOR.tolist()},
            "start": {"position_m": _START},
        }
    )


def _lpv_task(components: int = 5) -> TaskSpec:
    rng = np.random.default_rng(5)
    start = np.asarray(_START)
    means = [_ATTRACTOR + (start - _ATTRACTOR) * (k + 0.5) / components for k in range(components)]
    a_k = []
    for _ in range(components):
        skew = rng.normal(size=3)
        a_k.append(
            (
                -2.0 * np.eye(3)
                + np.array(
                    [[0.0, -skew[2], skew[1]], [skew[2], 0.0, -skew[0]], [-skew[1], skew[0], 0.0]]
                )
            ).tolist()
        )
    return TaskSpec.model_validate(
        {
            "name": "bench-lpv-k5",
            "ds": {
                "type": "lpv",
                "priors": [1.0 / components] * components,
                "means": [m.tolist() for m in means],
                "covariances": [(0.005 * np.eye(3)).tolist()] * components,
                "A": a_k,
                "attractor": _ATTRACTOR.tolist(),
                "potential": {"type": "quadratic", "P": np.eye(3).tolist()},
            },
            "start": {"position_m": _START},
        }
    )


def _push() -> PerturbationFile:
    return PerturbationFile.model_validate(
        {"profiles": [{"type": "step", "start_s": 1.0, "end_s": 2.0, "force": [0.0, 10.0, 0.0]}]}
    )


def _percentiles_us(samples_ns: np.ndarray) -> tuple[float, float]:
    p50, p99 = np.percentile(samples_ns, [50, 99]) / 1000.0
    return round(float(p50), 2), round(float(p99), 2)


def _peak_rss_mb(seconds: float) -> float:
    """Peak RSS [MB] of a child process running `pds sim` on the linear task for `seconds`."""
    script = (
        "import sys, tempfile, pathlib\n"
        "from pds.clients.bench.tick import _linear_task, _push\n"
        "from pds.server.runtime.lockstep import run_lockstep\n"
        "from pds.server.runtime.run_output import write_run\n"
        "from pds.server.control.robot_model import RobotModel\n"
        "from pds.sim_backend.mujoco_backend import MujocoBackend\n"
        "task, push = _linear_task(), _push()\n"
        "result = run_lockstep(task, push, float(sys.argv[1]), MujocoBackend(), RobotModel())\n"
        "with tempfile.TemporaryDirectory() as out:\n"
        "    write_run(pathlib.Path(out) / 'run', result, task, push, figure=False)\n"
    )
    subprocess.run([sys.executable, "-c", script, str(seconds)], check=True)
    peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(peak_kb / 1024.0, 1)


def run_tick_benchmark(seconds: float = 10.0, record: Path | None = None) -> dict[str, Any]:
    """Measure, each timed run `seconds` of simulated time and the peak-RSS run
    `RSS_RUN_FACTOR` times as long; print nothing, append a section to `record` (markdown;
    None: nowhere) and return the figures."""
    if not seconds > 0:
        raise RuntimeError(f"--seconds: expected a positive length, got {seconds:g}")
    robot = RobotModel()
    report: dict[str, Any] = {
        "date": record_date(),
        "timed_run_s": seconds,
    }
    runs = [
        ("linear", _linear_task(), None, True),
        ("lpv_k5", _lpv_task(), None, True),
        ("linear_friction", _linear_task(), IIWA14.joint_friction, True),
        ("contact", load_task(CONTACT_TASK), None, True),
    ]
    if tick_kernel.COMPILED:
        # The baseline in the same run: the tick's numpy reference instead of the kernel.
        runs.append(("linear_numpy", _linear_task(), None, False))
    for label, task, friction, compiled in runs:
        contact = task.contact is not None
        backend = (
            MujocoBackend.for_robot(IIWA14.name, scene="table")
            if contact
            else MujocoBackend(joint_friction=friction)
        )
        push = PerturbationFile() if contact else _push()
        kernel = tick_kernel.compiled_kernel() if compiled else tick_kernel.reference_kernel()
        with kernel if tick_kernel.COMPILED else contextlib.nullcontext():
            result = run_lockstep(task, push, seconds, backend, robot, measure=True)
        timings = result.timings
        if timings is None:
            raise RuntimeError("lockstep run returned no timings")
        controller = _percentiles_us(timings.controller_ns)
        step = _percentiles_us(timings.step_ns)
        tick = _percentiles_us(timings.tick_ns)
        report[f"controller_{label}_p50_us"], report[f"controller_{label}_p99_us"] = controller
        report[f"mj_step_{label}_run_p50_us"] = step[0]
        report[f"tick_{label}_p50_us"], report[f"tick_{label}_p99_us"] = tick
        report[f"realtime_factor_{label}"] = round(float(result.summary["realtime_factor"]), 2)
    report["controller_p50_us"] = report["controller_linear_p50_us"]
    report["controller_p99_us"] = report["controller_linear_p99_us"]
    report["mj_step_p50_us"] = report["mj_step_linear_run_p50_us"]
    report["controller_to_mj_step_ratio"] = round(
        report["controller_p50_us"] / report["mj_step_p50_us"], 2
    )
    report["realtime_factor"] = report["realtime_factor_linear"]
    report["contact_to_linear_tick_ratio"] = round(
        report["tick_contact_p50_us"] / report["tick_linear_p50_us"], 2
    )
    report["tick_kernel"] = "compiled" if tick_kernel.COMPILED else "numpy (not built)"
    if tick_kernel.COMPILED:
        report["controller_numpy_to_compiled_ratio"] = round(
            report["controller_linear_numpy_p50_us"] / report["controller_p50_us"], 2
        )
    rss_seconds = RSS_RUN_FACTOR * seconds
    report["peak_rss_mb"] = _peak_rss_mb(rss_seconds)
    report["peak_rss_run_s"] = rss_seconds
    report["machine"] = describe_machine()
    if record is not None:
        _append_record(record, report)
    return report


def _append_record(path: Path, report: dict[str, Any]) -> None:
    machine = report["machine"]
    ratio_met = report["controller_to_mj_step_ratio"] <= CONTROLLER_TO_STEP_TARGET
    realtime_met = report["realtime_factor"] >= REALTIME_FACTOR_TARGET
    rows = "".join(
        f"| {key} | {value} |\n" for key, value in report.items() if key not in ("machine", "date")
    )
    section = (
        f"\n## `pds bench tick`, {report['date']}\n\n"
        f"Machine: {machine['cpu']}, {machine['cores']} cores, {machine['platform']}, "
        f"Python {machine['python']}, numpy {machine['numpy']}, mujoco {machine['mujoco']}, "
        f"pinocchio {machine['pin']}.\n\n"
        f"Targets: controller p50 ≤ {CONTROLLER_TO_STEP_TARGET:g} × mj_step p50: "
        f"{'met' if ratio_met else 'not met'} ({report['controller_to_mj_step_ratio']}); "
        f"realtime factor ≥ {REALTIME_FACTOR_TARGET:g}: "
        f"{'met' if realtime_met else 'not met'} ({report['realtime_factor']}).\n\n"
        f"| figure | value |\n|---|---|\n{rows}"
    )
    append_to_record(path, section)
