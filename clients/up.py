"""`pds up`: the whole local deployment as processes: a controller with the MuJoCo backend, the
meshcat visualiser and the REST API (which serves the dashboard), joined over Zenoh on loopback,
with Zenoh authentication and access control on.

It prints the URLs, the API token and where the Zenoh credentials are, then supervises: a part
that exits is reported and restarted with backoff (a controller into a safe hold: it waits for
a resume), while the others stay up. Ctrl-C or SIGTERM stops everything.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from pds.protocol.transport import credentials_in, write_credentials

READY_TIMEOUT_S = 60.0
DEFAULT_REALTIME_PRIORITY = 80
"""On a small machine the dashboard's browser and the visualiser compete with the loop for the
cores; under SCHED_FIFO the loop keeps its pacing (docs/benchmarks.md, `pds bench viz`)."""
RESTART_DELAYS_S = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)
"""Waits before the 1st, 2nd, … restart of a part; the last repeats."""
HEALTHY_AFTER_S = 60.0
"""A part that ran this long before it exited starts again from the first delay."""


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


def _drain(process: subprocess.Popen[str], name: str, marker: str | None) -> None:
    """Keep reading a part's stdout so that it never blocks on a full pipe; say when a
    restarted part is ready again."""
    assert process.stdout is not None
    for line in process.stdout:
        if marker is not None and marker in line:
            print(f"pds up: {name} is back: {line.strip()}", flush=True)
            marker = None


@dataclass
class _Part:
    """One supervised process."""

    name: str
    args: list[str]
    ready_marker: str
    restart_args: list[str] = field(default_factory=list)
    """Added to `args` on a restart (a controller starts held)."""
    process: subprocess.Popen[str] | None = None
    started_s: float = 0.0
    restarts: int = 0
    delay_index: int = 0
    restart_at_s: float | None = None
    last_exit: int | None = None

    def start(self, env: dict[str, str], restart: bool) -> subprocess.Popen[str]:
        args = list(self.args)
        if restart:
            note = (
                f"restarted by pds up after it exited with code {self.last_exit} "
                f"(restart {self.restarts})"
            )
            args += [*self.restart_args, *(["--start-note", note] if self.restart_args else [])]
        self.process = _spawn(args, env)
        self.started_s = time.monotonic()
        return self.process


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
    state_dir: Path = Path(".pds")
    """Where the task database (unless `database` is given) and the Zenoh credentials live."""
    realtime_priority: int | None = DEFAULT_REALTIME_PRIORITY
    """SCHED_FIFO priority of the controller's loop, used where this user may (root or
    CAP_SYS_NICE); None: the ordinary scheduler."""
    zenoh_auth: bool = True
    """Zenoh authentication and access control; False: a trusted bench (with a warning)."""
    also_connect: tuple[str, ...] = ()
    """Other controllers' endpoints the API and the visualiser connect to (more robots)."""


def _zenoh_flags(deployment: Deployment) -> tuple[dict[str, list[str]], str]:
    """Per role, the flags that make a part join Zenoh; and what to say about it."""
    if not deployment.zenoh_auth:
        flags = {role: ["--no-zenoh-auth"] for role in ("controller", "operator", "observer")}
        return flags, "OFF (--no-zenoh-auth): a trusted bench only"
    folder = deployment.state_dir / "zenoh"
    files = credentials_in(folder) or write_credentials(folder)
    flags = {role: ["--zenoh-credentials", str(file)] for role, file in files.items()}
    return flags, (
        f"authenticated, access-controlled; credentials in {folder}/ (clients: "
        f"--zenoh-credentials {files['perturber']} or {files['operator']})"
    )


def run_up(deployment: Deployment) -> int:
    """Start the deployment and supervise it until it is stopped; the exit code."""
    robot = deployment.robot
    endpoint = f"tcp/127.0.0.1:{deployment.zenoh_port}"
    connect = [endpoint, *deployment.also_connect]
    env = dict(os.environ)
    token = env.get("PDS_API_TOKEN") or secrets.token_urlsafe(32)
    env["PDS_API_TOKEN"] = token
    zenoh, zenoh_line = _zenoh_flags(deployment)
    controller_args = ["controller", "--robot", robot, "--listen", endpoint, *zenoh["controller"]]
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
    database = deployment.database or deployment.state_dir / "api.sqlite3"
    api_args = ["api", "--port", str(deployment.api_port), "--db", str(database)]
    api_args += [arg for e in connect for arg in ("--connect", e)] + zenoh["operator"]
    viz_url = None
    parts = [_Part("controller", controller_args, "running", restart_args=["--start-held"])]
    if deployment.viz_port is not None:
        viz_url = f"http://127.0.0.1:{deployment.viz_port}/static/"
        api_args += ["--meshcat-url", viz_url]
        viz_args = ["viz", "--port", str(deployment.viz_port)]
        viz_args += ["--zmq-port", str(deployment.zmq_port), *zenoh["observer"]]
        viz_args += [arg for e in connect for arg in ("--connect", e)]
        parts.append(_Part("viz", viz_args, "pds viz: serving"))
    parts.append(_Part("api", api_args, "pds api: serving"))

    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    base = f"http://127.0.0.1:{deployment.api_port}"
    try:
        for part in parts:
            process = part.start(env, restart=False)
            if part.name == "api":
                _wait_for_http(f"{base}/healthz", process)
            else:
                _wait_for_line(process, part.ready_marker, f"the {part.name}")
        for part in parts:
            assert part.process is not None
            threading.Thread(
                target=_drain, args=(part.process, part.name, None), daemon=True
            ).start()
        print(
            f"pds up: robot {robot!r} on Zenoh {endpoint}, loop under the {scheduling}\n"
            f"pds up: Zenoh       {zenoh_line}\n"
            f"pds up: dashboard  {base}/ui/\n"
            f"pds up: 3-D view   {viz_url or '(off: --no-viz)'}\n"
            f"pds up: API        {base}\n"
            f"pds up: API docs   {base}/docs\n"
            f"pds up: API token  {token}\n"
            "pds up: Ctrl-C stops everything",
            flush=True,
        )
        while not stop.wait(0.2):
            for part in parts:
                _supervise(part, env)
        return 0
    except RuntimeError as err:
        print(f"pds up: error: {err}", file=sys.stderr)
        return 1
    finally:
        running = [p.process for p in reversed(parts) if p.process is not None]
        for process in running:
            if process.poll() is None:
                process.terminate()
        for process in running:
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        print("pds up: stopped", flush=True)


def _supervise(part: _Part, env: dict[str, str]) -> None:
    """Restart `part` with backoff once it has exited."""
    now = time.monotonic()
    if part.restart_at_s is None:
        if part.process is None or part.process.poll() is None:
            return
        part.last_exit = part.process.returncode
        if now - part.started_s >= HEALTHY_AFTER_S:
            part.delay_index = 0
        delay = RESTART_DELAYS_S[min(part.delay_index, len(RESTART_DELAYS_S) - 1)]
        part.delay_index += 1
        part.restart_at_s = now + delay
        held = " into a safe hold" if part.restart_args else ""
        print(
            f"pds up: {part.name} exited with code {part.last_exit}; restarting it{held} in "
            f"{delay:g} s (the other parts stay up)",
            flush=True,
        )
        return
    if now < part.restart_at_s:
        return
    part.restart_at_s = None
    part.restarts += 1
    process = part.start(env, restart=True)
    threading.Thread(
        target=_drain, args=(process, part.name, part.ready_marker), daemon=True
    ).start()
