"""`pds up`: the whole local deployment as processes: a controller with the MuJoCo backend (or,
with `--fake-robot`, driving `pds fake-robot` over the bridge, as it would a real arm), the
meshcat visualiser and the REST API (which serves the dashboard), joined over Zenoh on loopback,
with Zenoh authentication and access control on (and the bridge to the fake robot
authenticated with a key of its own).

It prints the URLs, the API token and where the Zenoh credentials are, then supervises: a part
that exits is reported and restarted with backoff (a controller into a safe hold: it waits for
a resume), while the others stay up. A restarted simulated controller resumes from the last
state frame it published, which `pds up` keeps (`LastState`), so that its clients see the arm
where it was instead of a jump back to the task's start pose. Ctrl-C or SIGTERM stops
everything.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from pds.clients.deploy.launcher import ChildProcess, LaunchError, launch, pds_command, stop_all
from pds.protocol.bridge_key import kept_bridge_key
from pds.protocol.link_impairment import ImpairmentSpec
from pds.protocol.robots import DEFAULT_ROBOT
from pds.protocol.transport import (
    SHARED_CONTROLLER_FILE,
    controller_user,
    credentials_in,
    write_credentials,
)

if TYPE_CHECKING:
    import zenoh

    from pds.protocol.state_wire import StateFrame

DEFAULT_REALTIME_PRIORITY = 80
"""On a small machine the dashboard's browser and the visualiser compete with the loop for the
cores; under SCHED_FIFO the loop keeps its pacing (docs/benchmarks.md, `pds bench viz`)."""
RESTART_DELAYS_S = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)
"""Waits before the 1st, 2nd, … restart of a part; the last repeats."""
HEALTHY_AFTER_S = 60.0
"""A part that ran this long before it exited starts again from the first delay."""


def _say_when_back(name: str, process: ChildProcess, marker: str) -> None:
    """Say when a restarted part is ready again (nothing if it exits first)."""
    with contextlib.suppress(LaunchError):
        line = process.wait_for_line(marker, timeout_s=None)
        print(f"pds up: {name} is back: {line.strip()}", flush=True)


@dataclass
class _Part:
    """One supervised process."""

    name: str
    args: list[str]
    ready_marker: str
    restart_args: list[str] = field(default_factory=list)
    """Added to `args` on a restart (a controller starts held)."""
    restart_state: Callable[[], list[str]] | None = None
    """Called on a restart for more arguments (a simulated controller's last state)."""
    process: ChildProcess | None = None
    started_s: float = 0.0
    restarts: int = 0
    delay_index: int = 0
    restart_at_s: float | None = None
    last_exit: int | None = None

    def start(self, env: dict[str, str], restart: bool) -> ChildProcess:
        args = list(self.args)
        if restart:
            note = (
                f"restarted by pds up after it exited with code {self.last_exit} "
                f"(restart {self.restarts})"
            )
            args += [*self.restart_args, *(["--start-note", note] if self.restart_args else [])]
            if self.restart_state is not None:
                args += self.restart_state()
        # The parts' errors go straight to the terminal.
        self.process = launch(f"pds {args[0]}", pds_command(*args), env, stderr_to_terminal=True)
        self.started_s = time.monotonic()
        return self.process


@dataclass(frozen=True)
class Deployment:
    """What `pds up` starts, and on which loopback ports."""

    robot: str = "arm1"
    robot_model: str = DEFAULT_ROBOT
    """Which arm the controller simulates and the visualiser draws (`pds.protocol.robots`)."""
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
    network: ImpairmentSpec | None = None
    """With a spec, a `pds relay` between the controllers and the API and visualiser, starting
    with this impairment (both directions; the dashboard changes it); None: no relay."""
    relay_port: int = 7448
    """The relay's Zenoh port, where the API, the visualiser and other clients connect."""
    fake_robot_port: int | None = None
    """With a port, the controller drives `pds fake-robot` over the bridge on this UDP port
    (docs/bridge.md), as it would a real arm's driver; None: MuJoCo in the controller."""
    bridge_auth: bool = True
    """With the fake robot: the bridge authenticated with the key kept in the state folder
    (`protocol.bridge_key.UP_KEY_FILE`, made on first use), given to both sides; False: a
    trusted bench (with a warning from each)."""
    scene: str = "none"
    """What surrounds the simulated arm (`sim_backend.scenes`): its MuJoCo, or the fake robot's."""
    controller_flags: tuple[str, ...] = ()
    """More flags for the controller (the bounds flags, `--bound-*`, that lower the robot's)."""


def _zenoh_flags(deployment: Deployment) -> tuple[dict[str, list[str]], str]:
    """Per role ("controller" for the robot's own), the flags that make a part join Zenoh;
    and what to say about it."""
    if not deployment.zenoh_auth:
        flags = {role: ["--no-zenoh-auth"] for role in ("controller", "operator", "observer")}
        return flags, "OFF (--no-zenoh-auth): a trusted bench only"
    folder = deployment.state_dir / "zenoh"
    robots = [deployment.robot]
    shared = folder / SHARED_CONTROLLER_FILE
    if shared.exists():
        print(
            f"pds up: {shared} was the controller credential that older deployments shared "
            "between robots (it could speak for every robot): replaced by "
            f"{controller_user(deployment.robot)}.json, the robot's own (a controller started "
            f"by hand takes its own too: pds credentials {folder} --robot ROBOT)",
            flush=True,
        )
    files = credentials_in(folder, robots) or write_credentials(folder, robots)
    flags = {role: ["--zenoh-credentials", str(file)] for role, file in files.items()}
    flags["controller"] = flags[controller_user(deployment.robot)]
    return flags, (
        f"authenticated, access-controlled; credentials in {folder}/ (clients: "
        f"--zenoh-credentials {files['observer']} to watch, e.g. pds state; "
        f"{files['perturber']} to push; {files['operator']} to control)"
    )


class LastState:
    """The last state frame a robot's controller published, kept while it runs so that a
    restarted simulated controller resumes there (`pds controller --initial-q/--initial-dq`):
    without it the arm would restart at the task's start pose, and its clients would see the
    end effector jump (0.32 m, from examples/tasks/linear_conservative.yaml's attractor back to
    its start; resumed, 0.1–0.2 mm: tests/clients/test_up.py).

    A Zenoh peer of the controller's endpoint (reconnecting when it restarts), as the observer;
    the frames go to a ring of one in Zenoh's own threads, and only the one at hand when the
    controller exits is decoded.

    Args:
        robot: The robot's id.
        endpoint: The controller's endpoint (its own, not a relay's: the state as it was).
        credentials: The observer's credentials file; None without authentication.
    """

    def __init__(self, robot: str, endpoint: str, credentials: Path | None) -> None:
        import zenoh

        from pds.clients.sdk.zenoh_session import open_session
        from pds.protocol.keys import state
        from pds.protocol.transport import ZenohCredentials

        self.robot = robot
        who = None if credentials is None else ZenohCredentials.load(credentials)
        self._session = open_session([], [endpoint], who)
        self._frames: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] = (
            self._session.declare_subscriber(state(robot), zenoh.handlers.RingChannel(1))
        )
        self._last: bytes | None = None

    def frame(self) -> StateFrame | None:
        """The last state frame seen (`protocol.state_wire.StateFrame`), or None."""
        from pds.protocol.state_wire import WireError, decode_state

        while (sample := self._frames.try_recv()) is not None:
            self._last = sample.payload.to_bytes()
        if self._last is None:
            return None
        try:
            return decode_state(self._last)
        except WireError:
            return None

    def resume_args(self) -> list[str]:
        """The controller's flags that resume the simulation from the last frame seen (none if
        it never published one: it then starts from the task's start pose, and says so)."""
        frame = self.frame()
        if frame is None:
            print(
                f"pds up: robot {self.robot!r}: no state of it was seen, its simulation restarts "
                "from the task's start pose",
                flush=True,
            )
            return []
        print(
            f"pds up: robot {self.robot!r}: its simulation resumes from its last published "
            f"state (tick {frame.sequence}, end effector at "
            f"{', '.join(f'{v:.3f}' for v in frame.ee_position)} m)",
            flush=True,
        )
        return [
            f"--initial-q={','.join(repr(float(v)) for v in frame.q)}",
            f"--initial-dq={','.join(repr(float(v)) for v in frame.dq)}",
        ]

    def close(self) -> None:
        self._session.close()


def _bridge_flags(deployment: Deployment) -> tuple[list[str], str]:
    """The flags that give both ends of the bridge its key; and what to say about it."""
    if not deployment.bridge_auth:
        return ["--no-bridge-auth"], "NOT authenticated (--no-bridge-auth): a trusted bench only"
    key = kept_bridge_key(deployment.state_dir)
    return ["--bridge-key", str(key)], f"authenticated (HMAC-SHA256), key in {key}"


def _private_state_dir(folder: Path) -> None:
    """Make the state folder 0700 if it is missing, and warn if it is open to others: the task
    database, the credentials and the bridge's key live in it. An existing folder's mode is
    the user's to change (it may be one that holds more than pds's state)."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    if folder.stat().st_mode & 0o077:
        print(
            f"pds up: warning: the state folder {folder} can be entered by other users: chmod "
            "700 it (its database and credentials files are 0600 in any case)",
            file=sys.stderr,
            flush=True,
        )


def run_up(deployment: Deployment) -> int:
    """Start the deployment and supervise it until it is stopped; the exit code."""
    robot = deployment.robot
    endpoint = f"tcp/127.0.0.1:{deployment.zenoh_port}"
    controllers = [endpoint, *deployment.also_connect]
    relay = _relay_part(deployment, controllers)
    connect = controllers if relay is None else [f"tcp/127.0.0.1:{deployment.relay_port}"]
    _private_state_dir(deployment.state_dir)
    env = dict(os.environ)
    token = env.get("PDS_API_TOKEN") or secrets.token_urlsafe(32)
    env["PDS_API_TOKEN"] = token
    zenoh, zenoh_line = _zenoh_flags(deployment)
    controller_args = ["controller", "--robot", robot, "--listen", endpoint, *zenoh["controller"]]
    controller_args += ["--robot-model", deployment.robot_model, *deployment.controller_flags]
    if deployment.fake_robot_port is None:
        controller_args += ["--scene", deployment.scene]
    if deployment.task is not None:
        controller_args += ["--task", str(deployment.task)]
    driver = None
    bridge_line = ""
    if deployment.fake_robot_port is not None:
        bridge = f"127.0.0.1:{deployment.fake_robot_port}"
        bridge_auth, bridge_line = _bridge_flags(deployment)
        controller_args += ["--backend", "bridge", "--bridge-listen", bridge, *bridge_auth]
        driver_args = ["fake-robot", "--controller", bridge, *bridge_auth]
        driver_args += ["--robot-model", deployment.robot_model, "--scene", deployment.scene]
        if deployment.task is not None:
            driver_args += ["--task", str(deployment.task)]
        if deployment.realtime_priority is not None:
            from pds.sim_backend.pacing import realtime_permitted

            if realtime_permitted(deployment.realtime_priority):
                # As a real arm's driver runs (libfranka's loop is SCHED_FIFO): on a small
                # machine the API, the visualiser and a browser would otherwise delay it past
                # its watchdog.
                driver_args += ["--realtime-priority", str(deployment.realtime_priority)]
        # Started first: the controller waits for its driver's hello before it says "running".
        driver = _Part("fake robot", driver_args, "states to")
    scheduling = "ordinary scheduler"
    if deployment.realtime_priority is not None:
        from pds.sim_backend.pacing import realtime_permitted

        if realtime_permitted(deployment.realtime_priority):
            controller_args += ["--realtime-priority", str(deployment.realtime_priority)]
            scheduling = f"SCHED_FIFO {deployment.realtime_priority}"
        else:
            scheduling = "ordinary scheduler (SCHED_FIFO needs root or CAP_SYS_NICE)"
    database = deployment.database or deployment.state_dir / "api.sqlite3"
    api_args = ["api", "--port", str(deployment.api_port), "--db", str(database)]
    api_args += [arg for e in connect for arg in ("--connect", e)] + zenoh["operator"]
    viz_url = None
    parts = [] if driver is None else [driver]
    last_state = None
    if driver is None:  # a driver keeps its arm's state itself across a controller's restart
        observer = deployment.state_dir / "zenoh" / "observer.json"
        last_state = LastState(robot, endpoint, observer if deployment.zenoh_auth else None)
    controller = _Part("controller", controller_args, "running", restart_args=["--start-held"])
    controller.restart_state = None if last_state is None else last_state.resume_args
    parts.append(controller)
    if relay is not None:
        parts.append(relay)
    if deployment.viz_port is not None:
        viz_url = f"http://127.0.0.1:{deployment.viz_port}/static/"
        api_args += ["--meshcat-url", viz_url]
        viz_args = ["viz", "--port", str(deployment.viz_port)]
        viz_args += ["--zmq-port", str(deployment.zmq_port), *zenoh["observer"]]
        viz_args += ["--robot-model", deployment.robot_model]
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
                process.wait_for_http(f"{base}/healthz")
            else:
                process.wait_for_line(part.ready_marker)
        backend = (
            "MuJoCo in the controller"
            if deployment.fake_robot_port is None
            else f"pds fake-robot over the bridge (udp 127.0.0.1:{deployment.fake_robot_port}), "
            f"{bridge_line}"
        )
        print(
            f"pds up: robot {robot!r} ({deployment.robot_model}) on Zenoh {endpoint}, loop under "
            f"the {scheduling}\n"
            f"pds up: backend    {backend}\n"
            f"pds up: Zenoh       {zenoh_line}\n"
            f"pds up: dashboard  {base}/ui/\n"
            f"pds up: 3-D view   {viz_url or '(off: --no-viz)'}\n"
            f"pds up: API        {base}\n"
            f"pds up: API docs   {base}/docs\n"
            f"pds up: API token  {token}\n"
            f"{_relay_line(deployment, connect[0]) if relay is not None else ''}"
            "pds up: Ctrl-C stops everything",
            flush=True,
        )
        _say_if_holding(base, robot)
        while not stop.wait(0.2):
            for part in parts:
                _supervise(part, env)
        return 0
    except LaunchError as err:
        print(f"pds up: error: {err}", file=sys.stderr)
        return 1
    finally:
        stop_all(p.process for p in reversed(parts) if p.process is not None)
        if last_state is not None:
            last_state.close()
        print("pds up: stopped", flush=True)


def _say_if_holding(base: str, robot: str) -> None:
    """A line after the banner when the controller holds the arm (a driver's link that failed at
    start-up, a start held on purpose): the hold would otherwise show only in the dashboard."""
    import json
    import urllib.request

    try:
        with urllib.request.urlopen(f"{base}/v1/robots/{robot}/status", timeout=5) as response:
            status = json.loads(response.read())
    except (OSError, ValueError):
        return  # the API answers later: the dashboard shows the mode
    if status.get("mode") != "holding":
        return
    why = status.get("hold_reason") or status.get("note") or "held"
    print(
        f"pds up: the controller HOLDS the arm ({why}): press Resume in the dashboard, or "
        f"POST {base}/v1/robots/{robot}/resume with the API token",
        flush=True,
    )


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
        target=_say_when_back, args=(part.name, process, part.ready_marker), daemon=True
    ).start()


def _relay_part(deployment: Deployment, controllers: list[str]) -> _Part | None:
    """The `pds relay` part between `controllers` and the other parts, if the deployment has
    one: the operator's credentials upstream, the dictionary for its clients."""
    spec = deployment.network
    if spec is None:
        return None
    args = ["relay", "--listen", f"tcp/127.0.0.1:{deployment.relay_port}", "--report-every", "60"]
    args += [arg for e in controllers for arg in ("--connect", e)]
    args += ["--delay-ms", f"{1e3 * spec.delay_s:g}", "--jitter-ms", f"{1e3 * spec.jitter_s:g}"]
    args += ["--loss", f"{spec.loss:g}", *(["--reorder"] if spec.reorder else [])]
    if deployment.zenoh_auth:
        folder = deployment.state_dir / "zenoh"
        args += ["--zenoh-credentials", str(folder / "operator.json")]
        args += ["--dictionary", str(folder / "dictionary.txt")]
    else:
        args.append("--no-zenoh-auth")
    return _Part("relay", args, "pds relay: running")


def _relay_line(deployment: Deployment, endpoint: str) -> str:
    spec = deployment.network
    assert spec is not None
    return (
        f"pds up: relay      {endpoint}: delay {1e3 * spec.delay_s:g} ms, jitter "
        f"{1e3 * spec.jitter_s:g} ms, loss {spec.loss:g}{', reordering' if spec.reorder else ''} "
        "each way (the API and the visualiser connect through it; so may other clients; the "
        "dashboard's Network panel changes it)\n"
    )
