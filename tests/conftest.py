"""Shared fixtures: the robot model, and closed-loop runs on the MuJoCo arm."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import RunResult, run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data" / "public-ds-models"

Simulate = Callable[..., RunResult]


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    return RobotModel()


@pytest.fixture
def simulate(robot: RobotModel) -> Simulate:
    """simulate(task_dict, profiles=[...], seconds=10.0) → RunResult on a fresh MuJoCo arm."""

    def run(
        task: dict[str, Any], profiles: list[dict[str, Any]] | None = None, seconds: float = 10.0
    ) -> RunResult:
        spec = TaskSpec.model_validate(task)
        perturbation = PerturbationFile.model_validate({"profiles": profiles or []})
        return run_lockstep(spec, perturbation, seconds, MujocoBackend(), robot)

    return run
