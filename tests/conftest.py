"""Shared fixtures: the robot model, closed-loop runs on the MuJoCo arm, Zenoh credentials, and
controller processes."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from pds.protocol.perturbation import PerturbationFile
from pds.protocol.task import TaskSpec
from pds.protocol.transport import ZenohCredentials, write_credentials
from pds.server.control.robot_model import RobotModel
from pds.server.runtime.lockstep import RunResult, run_lockstep
from pds.sim_backend.mujoco_backend import MujocoBackend

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data" / "public-ds-models"
HAVE_SHARED_DATA = SHARED_DATA.is_dir() or bool(os.environ.get("CI"))
"""Whether the tests of the public DS models run: `../shared` is beside this clone, or this is
CI, where they must run (and fail if the folder is missing)."""
needs_shared_data = pytest.mark.skipif(
    not HAVE_SHARED_DATA,
    reason=f"{SHARED_DATA} is not here: the public DS models come with ../shared beside the "
    "clone (CI has it)",
)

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


Credentials = dict[str, Path]
"""Zenoh role → its credentials file (`protocol.transport.write_credentials`)."""


@pytest.fixture(scope="session")
def credentials(tmp_path_factory: pytest.TempPathFactory) -> Credentials:
    """One deployment's Zenoh credentials for the whole test session."""
    return write_credentials(tmp_path_factory.mktemp("deployment") / "zenoh")


def as_role(credentials: Credentials, role: str) -> ZenohCredentials:
    return ZenohCredentials.load(credentials[role])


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


def zenoh_args(credentials: Credentials | None, role: str) -> list[str]:
    """The command-line flags that make a `pds` verb join Zenoh as `role` (or without
    authentication, when `credentials` is None)."""
    if credentials is None:
        return ["--no-zenoh-auth"]
    return ["--zenoh-credentials", str(credentials[role])]


@contextlib.contextmanager
def running_controller(
    robot: str, task: Path, credentials: Credentials | None, *extra: str
) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """A `pds controller` process listening on a free loopback port, until the block ends:
    (its Zenoh endpoint, the process). With `credentials`, it authenticates its peers and
    applies the access-control rules; None runs it on a "trusted bench", without either."""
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
            *zenoh_args(credentials, "controller"),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    errors: list[str] = []
    # Read stderr all along: the controller logs rejects there, and a full pipe would stall its
    # logging thread.
    reader = threading.Thread(target=lambda: errors.extend(process.stderr or ()), daemon=True)
    reader.start()
    try:
        assert process.stdout is not None
        ready = process.stdout.readline()
        if "running" not in ready:
            process.wait(timeout=30)
            reader.join(timeout=5)
            raise AssertionError(f"the controller did not start: {ready}{''.join(errors)}")
        yield endpoint, process
    finally:
        stop_process(process)
        reader.join(timeout=5)


def run_pds(*args: str, **options: Any) -> subprocess.CompletedProcess[str]:
    """`pds ARGS…` run to its end (60 s at most), its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "pds.clients.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        **options,
    )


@contextlib.contextmanager
def running_api(
    connect: str, credentials: Credentials | None, folder: Path, token: str
) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """A `pds api` process on a free loopback port, connected to `connect` as the operator,
    with its database and log in `folder`, once it answers /healthz: (its base URL, the
    process)."""
    port = free_port()
    log_path = folder / "api.log"
    # A file, not a pipe: uvicorn logs every request, and a full pipe would stall the server.
    with log_path.open("w") as log:
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pds.clients.cli",
                "api",
                "--port",
                str(port),
                "--db",
                str(folder / "api.sqlite3"),
                "--connect",
                connect,
                *zenoh_args(credentials, "operator"),
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PDS_API_TOKEN": token},
        )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            assert process.poll() is None, log_path.read_text()
            try:
                with urllib.request.urlopen(f"{base}/healthz", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.1)
        yield base, process
    finally:
        stop_process(process)
