"""The joint-limit zones keep the arm off its hard limits, whose constraint work no port meters.

The published LPV-DS "CShape-top-pqlf", placed as docs/task-files.md shows and started from its
first demonstration's start, drives the elbow (joint 4) into its limit about 6 s in. Without the
zones MuJoCo's limit constraint does work that only the simulator's energy error shows.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec, load_task
from pds.server.control.robot_model import RobotModel
from pds.server.control.task_space import joint_limit_zone_excess
from pds.server.runtime.lockstep import run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend
from tests.conftest import SHARED_DATA, Simulate, needs_shared_data

ZONE_OFF = {"stiffness_Nm_per_rad": 0.0, "damping_Nms_per_rad": 0.0}


def _cshape_task(zone: dict[str, float] | None) -> dict[str, Any]:
    path = SHARED_DATA / "lpvDS" / "CShape-top-pqlf.yml"
    starts = np.asarray(yaml.safe_load(path.read_text())["x0_all"], dtype=float)
    first_start = starts.reshape(3, -1, order="F")[:, 0] if starts.ndim == 1 else starts[:, 0]
    # ds_frame turns the model 180° about z: (x, y, z) → (−x, −y, z).
    start = first_start * np.array([-1.0, -1.0, 1.0])
    task: dict[str, Any] = {
        "name": "cshape_first_demonstration",
        "ds": {"file": str(path), "format": "lpvds", "layout": "column_major"},
        "ds_frame": {"quaternion_wxyz": [0.0, 0.0, 0.0, 1.0]},
        "start": {"position_m": start.tolist()},
    }
    if zone is not None:
        task["limits"] = {"joint_limit_zone": zone}
    return task


def _run_file_task(task: dict[str, Any], folder: Path, robot: RobotModel) -> dict[str, Any]:
    """Run a task that names a DS file, loaded as `pds sim` loads it, for 10 s."""
    path = folder / f"{len(list(folder.iterdir()))}.yaml"
    path.write_text(yaml.safe_dump(task))
    nothing = PerturbationFile.model_validate({"profiles": []})
    return run_lockstep(load_task(path), nothing, 10.0, MujocoBackend(), robot).summary


@needs_shared_data
def test_a_published_lpv_model_that_crossed_a_joint_limit_stays_off_it_and_passive(
    tmp_path: Path, robot: RobotModel
) -> None:
    without = _run_file_task(_cshape_task(ZONE_OFF), tmp_path, robot)
    # What the zones are for: without them the elbow reaches its hard limit, and the limit's
    # spring-damper does work no controller port meters.
    assert without["constraint_active_ticks"] > 100
    assert without["min_joint_limit_margin_rad"] < 0.0
    assert without["max_simulator_energy_error_J"] > 1e-3

    summary = _run_file_task(_cshape_task(None), tmp_path, robot)
    assert summary["passive"], summary["verdict_reasons"]
    assert summary["constraint_active_ticks"] == 0
    assert summary["min_joint_limit_margin_rad"] > np.radians(5.0)
    assert summary["max_simulator_energy_error_J"] < 1e-9
    assert summary["max_residual_drawup_J"] < 1e-6
    assert summary["max_independent_drawup_J"] < 1e-6
    assert summary["max_tank_difference_J"] < 1e-9
    assert summary["final_position_error_m"] < 0.02


def test_a_start_inside_a_joint_limit_zone_is_passive_and_audited_independently(
    simulate: Simulate, robot: RobotModel
) -> None:
    """The wrist starts inside its zone and the zone's spring pushes it out: the spring's
    potential is part of the storage, by the ledger and by the independent recomputation."""
    start_q = np.array([0.0, 0.6, 0.0, -1.2, 0.0, 1.95, 0.0])  # joint 6 at 112°, 8° from 120°
    task = {
        "name": "near_the_wrist_limit",
        "ds": {"type": "linear", "A": [[-1, 0, 0], [0, -1, 0], [0, 0, -1]]},
        "start": {"q_rad": start_q.tolist()},
    }
    attractor = robot.forward_position(start_q)
    task["ds"]["attractor"] = attractor.tolist()
    run = simulate(task, seconds=3.0)
    summary, data = run.summary, run.log.data
    assert summary["passive"], summary["verdict_reasons"]
    assert summary["constraint_active_ticks"] == 0
    zone = TaskSpec.model_validate(task).limits.joint_limit_zone
    excess = joint_limit_zone_excess(
        data["q"], robot.q_min + zone.width_rad, robot.q_max - zone.width_rad
    )
    assert np.abs(excess).max() > 0.0, "the run never entered a zone: the test tests nothing"
    assert summary["max_tank_difference_J"] < 1e-9
    assert summary["max_independent_drawup_J"] < 1e-6


def test_the_zone_spring_pushes_out_of_the_zone_and_is_zero_outside() -> None:
    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    np.testing.assert_array_equal(joint_limit_zone_excess(np.array([0.5, -0.5]), low, high), 0)
    np.testing.assert_allclose(
        joint_limit_zone_excess(np.array([1.25, -1.1]), low, high), [0.25, -0.1]
    )


@pytest.mark.parametrize("width", [0.0, -0.1, 0.6])
def test_a_zone_width_outside_its_range_is_refused(width: float) -> None:
    with pytest.raises(ValueError, match="width_rad"):
        TaskSpec.model_validate(
            {
                "name": "t",
                "ds": {"type": "linear", "A": [[-1, 0, 0], [0, -1, 0], [0, 0, -1]]},
                "limits": {"joint_limit_zone": {"width_rad": width}},
            }
        )
