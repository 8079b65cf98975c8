"""The reference runs of the lockstep regression test, and the recorder of their figures.

`python -m tests.server.lockstep_golden` records `tests/data/lockstep_golden.json`: for each
run, the SHA-256 of its logged trajectories (the bits) and every 50th tick of them (the values).
The values were recorded once, before the one-tick refactor (issue 11), and are kept: a later
recording only refreshes the bits and the machine they were recorded on. `--values NAME ...`
records the named runs' values anew too: for a change that rounds differently, in a run whose
dynamics amplify rounding past 1e-9 (the commit that does it says by how much they moved).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from pds.clients.bench.tick import describe_machine
from pds.protocol.perturbation import load_perturbation_file
from pds.protocol.task import TaskSpec, load_task
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import RunResult, TaskChange, run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend
from tests.conftest import REPO_ROOT

GOLDEN_PATH = REPO_ROOT / "tests" / "data" / "lockstep_golden.json"
SECONDS = 3.0
SAMPLE_EVERY = 50
COMPARED_COLUMNS = (
    "q",
    "dq",
    "tau",
    "tau_ext",
    "ee_position",
    "tank",
    "storage",
    "supplied",
    "dissipated",
    "residual",
    "saturation_scale",
)
_TASKS = REPO_ROOT / "examples" / "tasks"
_PERTURBATIONS = REPO_ROOT / "examples" / "perturbations"
# (run name, task file, perturbation file, the file of a task switched to at 1.5 s or None)
RUNS = (
    ("linear_conservative-random", "linear_conservative", "random", None),
    ("linear_rotational-push", "linear_rotational", "push_then_release", None),
    ("lpv_two_phase-impulse", "lpv_two_phase", "impulse", None),
    ("modulated_obstacle-hand_spring", "modulated_obstacle", "hand_spring", None),
    ("baseline_rotational-push", "baseline_rotational", "push_then_release", None),
    ("linear_rotational-switch", "linear_rotational", "random", "linear_conservative"),
)


def run(name: str) -> RunResult:
    """The named reference run, on a fresh MuJoCo backend."""
    _, task_name, perturbation_name, switch_to = next(r for r in RUNS if r[0] == name)
    task = load_task(_TASKS / f"{task_name}.yaml")
    changes: list[TaskChange] = []
    if switch_to is not None:
        target: TaskSpec = load_task(_TASKS / f"{switch_to}.yaml")
        changes.append(TaskChange(1.5, target))
    perturbation = load_perturbation_file(_PERTURBATIONS / f"{perturbation_name}.yaml")
    return run_lockstep(task, perturbation, SECONDS, MujocoBackend(), RobotModel(), changes=changes)


def digest(result: RunResult) -> str:
    """SHA-256 of the compared columns' bits."""
    sha = hashlib.sha256()
    for column in COMPARED_COLUMNS:
        sha.update(np.ascontiguousarray(result.log.data[column]).tobytes())
    return sha.hexdigest()


def samples(result: RunResult) -> dict[str, Any]:
    """Every SAMPLE_EVERY-th tick of the compared columns."""
    return {c: result.log.data[c][::SAMPLE_EVERY].tolist() for c in COMPARED_COLUMNS}


def machine() -> dict[str, str]:
    """What the bits depend on besides the code: the CPU and the numerical libraries."""
    described = describe_machine()
    return {key: described[key] for key in ("cpu", "python", "numpy", "mujoco", "pin")}


def record(new_values: Sequence[str] = ()) -> None:
    """Record every run's bits; keep its recorded values unless it is named in `new_values`."""
    names = [r[0] for r in RUNS]
    unknown = sorted(set(new_values) - set(names))
    if unknown:
        raise SystemExit(f"--values: no run named {unknown}; the runs are {names}")
    previous = json.loads(GOLDEN_PATH.read_text()) if GOLDEN_PATH.exists() else {}
    runs: dict[str, Any] = {}
    for name in names:
        result = run(name)
        kept = None if name in new_values else previous.get("runs", {}).get(name, {}).get("samples")
        runs[name] = {"sha256": digest(result), "samples": kept or samples(result)}
        print(name, runs[name]["sha256"], "values recorded anew" if kept is None else "")
    GOLDEN_PATH.write_text(json.dumps({"machine": machine(), "runs": runs}) + "\n")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Record the lockstep regression reference.")
    parser.add_argument(
        "--values", nargs="+", default=(), metavar="NAME", help="runs whose values to record anew"
    )
    sys.exit(record(parser.parse_args().values))
