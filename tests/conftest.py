"""Shared fixtures: the robot model, and closed-loop runs on the MuJoCo arm."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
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


def free_port() -> int:
    """A TCP port free on loopback now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def stop_process(process: subprocess.Popen[Any]) -> None:
    """SIGTERM, then SIGKILL if it does not stop within 10 s."""
    process.terminate()
    try:
        process.wait(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


@contextlib.contextmanager
def running_controller(robot: str, task: Path) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """A `pds controller` process listening on a free loopback port, until the block ends:
    (its Zenoh endpoint, the process)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pds.clients.cli",
            "controller",
            "--robot",
            robot,
            "--task",
            str(task),
            "--listen",
            endpoint,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        ready = process.stdout.readline()
        assert "running" in ready, process.stderr.read() if process.stderr else ready
        yield endpoint, process
    finally:
        stop_process(process)
