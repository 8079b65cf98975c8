"""`pds up`: the whole local deployment as processes: a controller with the MuJoCo backend, the
meshcat visualiser and the REST API (which serves the dashboard), joined over Zenoh on loopback.
Prints the URLs and the API token, and stops everything on Ctrl-C or SIGTERM (or when one part
dies)."""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

READY_TIMEOUT_S = 60.0
DEFAULT_REALTIME_PRIORITY = 80
"""On a small machine the dashboard's browser and the visualiser compete with the loop for the
cores; under SCHED_FIFO the loop keeps its pacing (docs/benchmarks.md, `pds bench viz`)."""


def _spawn(args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "pds.clients.cli", *args],
        stdout=subprocess.PIPE,
        stderr=None,  # the parts' errors go straight to the terminal
        text=True,
        env=env,
    )


def _wait_for_line(process: subprocess.Popen[str], marker: str, what: str) -> str:
    assert process.stdout is not None
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if marker in line:
            return line.strip()
        if not line and process.poll() is not None:
            raise RuntimeError(f"{what} exited with code {process.returncode} before it was ready")
    raise RuntimeError(f"{what} was not ready within {READY_TIMEOUT_S:g} s")


def _wait_for_http(url: str, process: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the API exited with code {process.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=1.0) as response:
                if response.status == 200:
                    return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"the API did not answer {url} within {READY_TIMEOUT_S:g} s")


def _drain(process: subprocess.Popen[str]) -> None:
    """Keep reading a part's stdout so that it never blocks on a full pipe."""
    assert process.stdout is not None
    for _line in process.stdout:
        pass


@dataclass(frozen=True)
class Deployment:
    """What `pds up` starts, and on which loopback ports."""

    robot: str = "arm1"
    task: Path | None = None
    api_port: int = 8000
    zenoh_port: int = 7447
    viz_port: int | None = 7000
    """The meshcat viewer's port; None: no visualiser."""
    zmq_port: int = 6000
    database: Path | None = None
    realtime_priority: int | None = DEFAULT_REALTIME_PRIORITY
    """SCHED_FIFO priority of the controller's loop, used where this user may (root or
    CAP_SYS_NICE); None: the ordinary scheduler."""


def run_up(deployment: Deployment) -> int:
    """Start the deployment and block until it is stopped; the exit code."""
    robot = deployment.robot
    endpoint = f"tcp/127.0.0.1:{deployment.zenoh_port}"
    env = dict(os.environ)
    token = env.get("PDS_API_TOKEN") or secrets.token_urlsafe(32)
    env["PDS_API_TOKEN"] = token
    controller_args = ["controller", "--robot", robot, "--listen", endpoint]
    if deployment.task is not None:
        controller_args += ["--task", str(deployment.task)]
    scheduling = "ordinary scheduler"
    if deployment.realtime_priority is not None:
        from pds.server.service.pacing import realtime_permitted

        if realtime_permitted(deployment.realtime_priority):
            controller_args += ["--realtime-priority", str(deployment.realtime_priority)]
            scheduling = f"SCHED_FIFO {deployment.realtime_priority}"
        else:
            scheduling = "ordinary scheduler (SCHED_FIFO needs root or CAP_SYS_NICE)"
    api_args = ["api", "--port", str(deployment.api_port), "--connect", endpoint]
    if deployment.database is not None:
        api_args += ["--db", str(deployment.database)]
    viz_url = None
    if deployment.viz_port is not None:
        viz_url = f"http://127.0.0.1:{deployment.viz_port}/static/"
        api_args += ["--meshcat-url", viz_url]
    viz_args = [
        "viz",
        "--connect",
        endpoint,
        "--port",
        str(deployment.viz_port),
        "--zmq-port",
        str(deployment.zmq_port),
    ]

    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    parts: list[tuple[str, subprocess.Popen[str]]] = []
    try:
        controller = _spawn(controller_args, env)
        parts.append(("controller", controller))
        _wait_for_line(controller, "running", "the controller")
        if viz_url is not None:
            viz = _spawn(viz_args, env)
            parts.append(("viz", viz))
            _wait_for_line(viz, "pds viz: serving", "the visualiser")
        api = _spawn(api_args, env)
        parts.append(("api", api))
        base = f"http://127.0.0.1:{deployment.api_port}"
        _wait_for_http(f"{base}/healthz", api)
        for _name, process in parts:
            threading.Thread(target=_drain, args=(process,), daemon=True).start()
        print(
            f"pds up: robot {robot!r} on Zenoh {endpoint}, loop under the {scheduling}\n"
            f"pds up: dashboard  {base}/ui/\n"
            f"pds up: 3-D view   {viz_url or '(off: --no-viz)'}\n"
            f"pds up: API        {base}\n"
            f"pds up: API docs   {base}/docs\n"
            f"pds up: API token  {token}\n"
            "pds up: Ctrl-C stops everything",
            flush=True,
        )
        while not stop.wait(0.2):
            for name, process in parts:
                if process.poll() is not None:
                    print(f"pds up: {name} exited ({process.returncode}); stopping", flush=True)
                    return 1
        return 0
    except RuntimeError as err:
        print(f"pds up: error: {err}", file=sys.stderr)
        return 1
    finally:
        for _name, process in reversed(parts):
            if process.poll() is None:
                process.terminate()
        for _name, process in reversed(parts):
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        print("pds up: stopped", flush=True)
