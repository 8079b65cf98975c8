"""The deployment across hosts, without a Docker engine: each service a process on a host of
its own (a network namespace, `tests.deploy.netns`), started with the command and environment
the compose file gives it (`compose_services`), all of them Zenoh clients of `pds router`.

What it shows (issue 14): the parts start in any order (the API and the controller before the
router: they wait, and the API answers 503, then 200); a task sent over REST to the API host
drives the controller on its host, and the visualiser on a third draws the arm moving; the
parts talk to the router only; a client without credentials, or with a guessed password,
cannot join the router, so its wrench messages and forged state frames are never delivered
(the controller's counters do not move); an authenticated perturber's forged state frames are
dropped by the router's access rules, and its unsigned wrench messages, which the rules let
through, are refused and counted by the controller; a restarted controller comes back to the
API, and so do all parts after a restarted router.

Skipped where namespaces cannot be made (not root); under CI it must run.
"""

from __future__ import annotations

import json
import os
import re
import struct
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from websockets.sync.client import connect

from pds.clients.deploy.launcher import ChildProcess, launch, pds_command, stop_all
from pds.clients.sdk.zenoh_session import open_session
from pds.protocol.transport import ZenohCredentials
from tests.conftest import REPO_ROOT, eventually, run_pds
from tests.deploy.netns import Host, hosts, netns_unavailable
from tests.viz.meshcat_commands import command_paths, meshcat_commands

ROBOT = "arm1"
TOKEN = "topology-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ROUTER = "tcp/router:7447"
"""Where every part connects: the router's host by name, as on a compose network."""
API_PORT, VIZ_PORT = 8000, 7000
HOST_NAMES = ("router", "controller", "api", "viz", "client")
READY = {
    "router": "pds router: routing",
    "controller": "running",
    "api": "pds api: serving",
    "viz": "pds viz: serving meshcat",
}
FAKE_SEQUENCE = 987_654_321
ATTRACTOR = [0.5, 0.1, 0.4]

_UNAVAILABLE = netns_unavailable()
pytestmark = pytest.mark.skipif(
    _UNAVAILABLE is not None and not os.environ.get("CI"),
    reason=f"network namespaces: {_UNAVAILABLE} (under CI this test must run)",
)


def compose_services(secrets: Path, data: Path) -> dict[str, list[str]]:
    """Each service's `pds` arguments as docker/docker-compose.yml gives them (with its
    defaults), run from the repository's root as the image runs them from its own: keep in
    step with the compose file. Credentials come from files mounted as secrets (`secrets`,
    /run/secrets/ in the containers), named on the command line, never baked into an image;
    `data` stands for the volumes."""

    def role(name: str) -> list[str]:
        return ["--zenoh-credentials", str(secrets / f"{name}.json")]

    return {
        "router": ["router", "--listen", "tcp/0.0.0.0:7447", *role("router")],
        "controller": [
            *("controller", "--robot", ROBOT, "--robot-model", "iiwa14"),
            *("--task", "examples/tasks/linear_conservative.yaml", "--connect", ROUTER),
            *role(f"controller-{ROBOT}"),
            *("--timing-out", str(data / f"{ROBOT}-timing.json")),
        ],
        "api": [
            *("api", "--host", "0.0.0.0", "--port", str(API_PORT)),
            *("--db", str(data / "api.sqlite3"), "--connect", ROUTER, *role("operator")),
            *("--meshcat-url", f"http://127.0.0.1:{VIZ_PORT}/static/"),
        ],
        "viz": [
            *("viz", "--host", "0.0.0.0", "--port", str(VIZ_PORT), "--connect", ROUTER),
            *("--robot-model", "iiwa14", *role("observer")),
        ],
        "perturb": [
            *("perturb", "--robot", ROBOT, "--connect", ROUTER, *role("perturber")),
            "examples/perturbations/push_then_release.yaml",
        ],
    }


COMPOSE_ENVIRONMENT = {"PDS_API_TOKEN": TOKEN}
"""What the compose file passes through from the host's environment."""
SERVICE_HOSTS = {"perturb": "client"}
"""The host a service runs on, where it is not the one named after it."""


def _eventually(probe: Callable[[], Any], what: str, timeout_s: float = 20.0) -> Any:
    return eventually(probe, what, timeout_s, poll_s=0.1)


@dataclass
class Deployment:
    """The hosts, the services running on them, and what was seen while they started."""

    hosts: dict[str, Host]
    services: dict[str, list[str]]
    secrets: Path
    api: httpx.Client
    processes: dict[str, ChildProcess] = field(default_factory=dict)
    seen: dict[str, Any] = field(default_factory=dict)
    received: list[int] = field(default_factory=lambda: [0])
    """How many state frames and events the watcher got (it works)."""
    forged: list[str] = field(default_factory=list)
    """Keys of the forged frames and events that reached the watcher: none may."""

    def watch(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: a state frame or an event, as any observer receives it."""
        self.received[0] += 1
        payload = sample.payload.to_bytes()
        if payload[16:24] == struct.pack("<Q", FAKE_SEQUENCE) or b"FAKE" in payload:
            self.forged.append(str(sample.key_expr))

    def start(self, name: str) -> ChildProcess:
        """Start service `name` on its host, as the compose file does."""
        host = SERVICE_HOSTS.get(name, name)
        process = launch(
            f"pds {name} (host {host})",
            self.hosts[host].command(pds_command(*self.services[name])),
            {**os.environ, **COMPOSE_ENVIRONMENT},
            cwd=REPO_ROOT,
        )
        self.processes[name] = process
        return process

    def status_code(self) -> int:
        try:
            return self.api.get(f"/v1/robots/{ROBOT}/status").status_code
        except httpx.TransportError:
            return 0

    def status(self) -> dict[str, Any]:
        response = self.api.get(f"/v1/robots/{ROBOT}/status")
        assert response.status_code == 200, response.text
        return dict(response.json())


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    """The deployment, started in the order that once failed: the API and the controller
    (and the visualiser) first, the router last."""
    if _UNAVAILABLE is not None:
        pytest.fail(f"network namespaces are needed under CI: {_UNAVAILABLE}")
    folder = tmp_path_factory.mktemp("topology")
    secrets = folder / "secrets"
    made = run_pds("credentials", str(secrets), "--robot", ROBOT)
    assert made.returncode == 0, made.stderr
    started_s = time.monotonic()
    with (
        hosts(HOST_NAMES) as made_hosts,
        httpx.Client(
            base_url=f"http://{made_hosts['api'].address}:{API_PORT}",
            timeout=10.0,
            trust_env=False,  # the workstation reaches its hosts directly, never via a proxy
        ) as api,
    ):
        deployment = Deployment(made_hosts, compose_services(secrets, folder), secrets, api)
        try:
            for name in ("api", "controller", "viz"):
                deployment.start(name)
            deployment.processes["api"].wait_for_http(f"{api.base_url}/healthz")
            deployment.seen["healthz_before"] = api.get("/healthz").json()
            deployment.seen["status_before"] = deployment.status_code()
            # The controller, a client of the router, waits for it; the visualiser, a peer
            # (Zenoh keeps trying its endpoint), serves meanwhile.
            deployment.processes["controller"].wait_for_line("waiting for the Zenoh router")
            deployment.processes["viz"].wait_for_line(READY["viz"])
            deployment.seen["waiting_s"] = time.monotonic() - started_s
            router_s = time.monotonic()
            deployment.start("router").wait_for_line(READY["router"])
            _eventually(lambda: deployment.status_code() == 200, "the API to reach arm1", 60.0)
            deployment.seen["router_to_api_200_s"] = time.monotonic() - router_s
            deployment.seen["healthz_after"] = api.get("/healthz").json()
            deployment.processes["controller"].wait_for_line(READY["controller"])
            deployment.seen["started_s"] = time.monotonic() - started_s
            # An observer on the workstation, a client of the router like any.
            router = f"tcp/{made_hosts['router'].address}:7447"
            observer = ZenohCredentials.load(secrets / "observer.json")
            watcher = open_session([], [router], observer, mode="client")
            for key in ("pds/*/state/**", "pds/*/events"):
                watcher.declare_subscriber(key, deployment.watch)
            yield deployment
            watcher.close()
        finally:
            stop_all(reversed(list(deployment.processes.values())))
    print(f"\ntopology: {json.dumps(deployment.seen)}", file=sys.stderr)


def test_parts_started_before_the_router_wait_for_it_and_the_api_answers_503_meanwhile(
    deployment: Deployment,
) -> None:
    seen = deployment.seen
    assert seen["healthz_before"] == {"status": "ok", "zenoh": {"state": "waiting", "mode": "peer"}}
    assert seen["status_before"] == 503
    assert seen["healthz_after"]["zenoh"]["state"] == "connected"
    assert all(process.poll() is None for process in deployment.processes.values())
    assert seen["router_to_api_200_s"] < 30.0


def test_a_task_over_rest_drives_the_controller_and_the_visualiser_draws_it(
    deployment: Deployment,
) -> None:
    """REST on the API host → the controller on its host → state to the viewer on a third,
    each only through the router."""
    api = deployment.api
    revision = api.get(f"/v1/robots/{ROBOT}/state").json()["task_revision"]
    viz = deployment.hosts["viz"]
    with connect(f"ws://{viz.address}:{VIZ_PORT}/", proxy=None) as socket:
        scene = meshcat_commands(socket, 2.0)
        root = f"/meshcat/pds/{ROBOT}"
        assert any(path.startswith(f"{root}/links/") for path in command_paths(scene, "set_object"))
        spec = {
            "name": "reach",
            "ds": {"type": "linear", "A": [[-1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]},
        }
        spec["ds"]["attractor"] = ATTRACTOR
        created = api.post("/v1/tasks", json={"spec": spec}, headers=AUTH)
        assert created.status_code == 201, created.text
        activated = api.put(
            f"/v1/robots/{ROBOT}/task", json={"task_id": created.json()["id"]}, headers=AUTH
        )
        assert activated.status_code == 200, activated.text
        moving = meshcat_commands(socket, 2.0)
    link = re.compile(rf"{root}/links/\d+")
    poses = [path for path in command_paths(moving, "set_transform") if link.fullmatch(path)]
    # A moving arm is posed at the scene rate, ~30 times a second, for each of its links.
    assert len(poses) >= 30, len(poses)

    def distance() -> float:
        position = api.get(f"/v1/robots/{ROBOT}/state").json()["ee_position"]
        return float(sum((a - b) ** 2 for a, b in zip(position, ATTRACTOR, strict=True)) ** 0.5)

    _eventually(lambda: distance() < 0.01, "the arm at the REST task's attractor")
    assert api.get(f"/v1/robots/{ROBOT}/state").json()["task_revision"] > revision


def _zenoh_peers(host: Host, served: set[int]) -> set[str]:
    """The far ends of the host's established TCP connections, less loopback and less those
    made to the ports it serves (the workstation's HTTP)."""
    peers = set()
    for line in host.run("ss", "-Htn", "state", "established").splitlines():
        local, remote = line.split()[-2:]
        if remote.startswith("127.") or int(local.rsplit(":", 1)[1]) in served:
            continue
        peers.add(remote)
    return peers


def test_the_parts_talk_to_the_router_only(deployment: Deployment) -> None:
    router = f"{deployment.hosts['router'].address}:7447"
    for name, served in (("controller", set()), ("api", {API_PORT}), ("viz", {VIZ_PORT})):
        assert _zenoh_peers(deployment.hosts[name], served) == {router}, name


_ATTACK = (
    textwrap.dedent(
        """
    import json, struct, sys, time, zenoh
    endpoint, user, password = sys.argv[1], sys.argv[2], sys.argv[3]

    def config(mode):
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        c.insert_json5("connect/endpoints", json.dumps([endpoint]))
        c.insert_json5("connect/timeout_ms", "3000")
        if user:
            usrpwd = {"user": user, "password": password}
            c.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        return c

    got = {}
    try:
        session = zenoh.open(config("client"))
        got["client"] = "opened"
    except zenoh.ZError:
        got["client"] = "refused"
        session = zenoh.open(config("peer"))  # a peer opens without a link: it puts anyway
    time.sleep(1.0)
    got["linked"] = bool(session.info.routers_zid() or session.info.peers_zid())

    def ask(verb, body):
        replies = session.get(f"pds/ROBOT/control/{verb}", payload=json.dumps(body), timeout=3.0)
        return [r.ok.payload.to_string() for r in replies if r.ok is not None]

    # As itself (the rules grant no other identity's key), sealed to any public key: the
    # key it cannot read, the session's wrench key it can.
    seal_to = "CQkJCQkJCQkJCQkJCQkJCQkJCQkJCQkJCQkJCQkJCQk"
    got["open"] = ask(f"session/{user or 'anonymous'}",
                      {"action": "open", "limits": {"max_force_N": 200}, "seal_to": seal_to})
    got["hold"] = ask("hold", {})
    key = json.loads(got["open"][0])["grant"]["wrench_key"] if got["open"] else "pds/ROBOT/wrench/x"
    for sequence in range(1, 201):
        body = struct.pack("<4sHHQd6dd", b"PDSW", 3, 0, sequence, 0.0,
                           0.0, 200.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        session.put(key, body + bytes(16))  # a version-3 message with a wrong tag
        session.put(key, body[:80])         # a malformed one
        time.sleep(0.002)
    frame = bytearray(568)
    struct.pack_into("<4sHHBB2xIQdI4x", frame, 0, b"PDSS", 5, 7, 2, 0, 0, FAKE, 1.0, 0)
    token = session.liveliness().declare_token("pds/fake/alive")
    for _ in range(50):
        session.put("pds/ROBOT/state", bytes(frame))
        session.put("pds/ROBOT/state/viz", bytes(frame))
        session.put("pds/fake/state/viz", bytes(frame))
        session.put("pds/ROBOT/events", json.dumps(
            {"type": "fault", "robot": "ROBOT", "time_s": 0.0, "detail": "FAKE"}))
        time.sleep(0.02)
    time.sleep(0.5)
    print(json.dumps(got), flush=True)
    token.undeclare()
    session.close()
    """
    )
    .replace("ROBOT", ROBOT)
    .replace("FAKE", str(FAKE_SEQUENCE))
)
"""A raw Zenoh script (no pds code) on the client host: it joins the router as a client (as a
peer, which opens without a link, if the router refuses it), asks for a big perturbation
session and a hold, pushes with whatever it got, and forges state frames, a fault event and a
robot. Prints one JSON line of what it got back."""


def _attack(deployment: Deployment, user: str = "", password: str = "") -> dict[str, Any]:
    router = f"tcp/{deployment.hosts['router'].address}:7447"
    output = deployment.hosts["client"].run(
        sys.executable, "-c", _ATTACK, router, user, password, timeout_s=90.0
    )
    return dict(json.loads(output.strip().splitlines()[-1]))


def _spoofed_nothing(deployment: Deployment) -> None:
    assert deployment.received[0] > 0 and deployment.forged == []
    api = deployment.api
    assert api.get(f"/v1/robots/{ROBOT}/state").json()["sequence"] != FAKE_SEQUENCE
    assert api.get("/v1/robots").json()["data"] == [ROBOT]
    assert api.get("/v1/robots/fake/state").status_code == 404
    events = api.get(f"/v1/robots/{ROBOT}/events?limit=100").json()["data"]
    assert not any(event["detail"] == "FAKE" for event in events)
    assert deployment.status()["sessions"] == []


@pytest.mark.parametrize("who", ["nobody", "a guessed password"])
def test_a_client_without_valid_credentials_cannot_join_push_or_spoof(
    who: str, deployment: Deployment
) -> None:
    before = deployment.status()
    user, password = ("", "") if who == "nobody" else ("perturber", "guessed")
    got = _attack(deployment, user, password)
    # The router refused the session: nothing it sent was delivered to anyone.
    assert got == {"client": "refused", "linked": False, "open": [], "hold": []}
    after = deployment.status()
    for count in ("rejected_wrenches", "rejected_commands", "rejects"):
        assert after[count] == before[count], count
    _spoofed_nothing(deployment)


def test_an_authenticated_perturber_spoofs_nothing_and_its_forged_pushes_are_counted(
    deployment: Deployment,
) -> None:
    """With valid credentials the router routes what its rules allow: a perturber may open a
    session and put wrench messages, which the controller then checks (their tags) and counts;
    it may not hold the arm, nor publish on a robot's state or events keys (refused by the
    router, never delivered)."""
    rejects_before = deployment.status()["rejects"]
    perturber = json.loads((deployment.secrets / "perturber.json").read_text())
    got = _attack(deployment, perturber["user"], perturber["password"])
    assert got["client"] == "opened" and got["hold"] == []
    (opened,) = got["open"]
    grant = json.loads(opened)["grant"]
    status = deployment.status()
    added = {k: v - rejects_before.get(k, 0) for k, v in status["rejects"].items()}
    assert {k: v for k, v in added.items() if v} == {"bad_tag": 200, "malformed": 200}
    assert [s["messages"] for s in status["sessions"]] == [0]
    controller = deployment.processes["controller"]
    assert any("bad_tag" in line for line in controller.last_lines())  # logged, too
    # Its key was sealed to the attacker: the router saw none. The operator revokes it.
    assert "key" not in grant and "sealed_key" in grant
    closed = deployment.api.delete(
        f"/v1/robots/{ROBOT}/perturbations/{grant['session']}", headers=AUTH
    )
    assert closed.status_code in (200, 204), closed.text
    _spoofed_nothing(deployment)


def test_the_compose_files_perturbation_client_pushes_the_robot_through_the_router(
    deployment: Deployment,
) -> None:
    perturb = deployment.start("perturb")
    perturb.wait_for_exit(timeout_s=60.0)
    report = json.loads(perturb.last_lines()[-1])
    assert report["peak_force_N"] == pytest.approx(15.0) and report["work_J"] != 0.0, report
    assert deployment.status()["sessions"] == []  # closed at the end of the file


def test_a_restarted_controller_comes_back_to_the_api(deployment: Deployment) -> None:
    api = deployment.api
    deployment.processes["controller"].stop()
    _eventually(lambda: api.get("/v1/robots").json()["data"] == [], "the controller's leaving")
    assert deployment.status_code() == 503
    deployment.start("controller").wait_for_line(READY["controller"])
    _eventually(lambda: deployment.status_code() == 200, "the controller back at the API")
    events = api.get(f"/v1/robots/{ROBOT}/events?limit=100").json()["data"]
    kinds = [event["type"] for event in events if event.get("source") == "api"]
    assert kinds[-2:] == ["controller_lost", "controller_up"], kinds


def test_after_a_restarted_router_every_part_is_back(deployment: Deployment) -> None:
    api = deployment.api
    deployment.processes["router"].stop()
    _eventually(
        lambda: api.get("/healthz").json()["zenoh"]["state"] == "waiting", "the API's notice"
    )
    deployment.start("router").wait_for_line(READY["router"])
    _eventually(lambda: deployment.status_code() == 200, "the API through the new router")

    def fresh_state() -> bool:
        return bool(api.get(f"/v1/robots/{ROBOT}/state").json()["age_s"] < 0.5)

    _eventually(fresh_state, "fresh state frames through the new router")
    assert api.get("/healthz").json()["zenoh"]["state"] == "connected"
    with connect(f"ws://{deployment.hosts['viz'].address}:{VIZ_PORT}/", proxy=None) as socket:
        scene = command_paths(meshcat_commands(socket, 1.5), "set_object")
    assert any(path.startswith(f"/meshcat/pds/{ROBOT}/links/") for path in scene)
    for name in READY:  # the long-running services (the perturbation client is a one-shot)
        assert deployment.processes[name].poll() is None, name
